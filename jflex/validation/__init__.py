"""Argument checks shared by every layer (the base of jflex: it imports nothing of jflex)."""

from ._checks import as_matrix as as_matrix
from ._checks import as_real_array as as_real_array
from ._checks import as_square as as_square
from ._checks import check_finite as check_finite
from ._checks import check_option as check_option
from ._checks import check_range as check_range
from ._checks import is_concrete as is_concrete
