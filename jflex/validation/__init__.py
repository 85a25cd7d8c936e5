"""Argument checks shared by every layer (the base of jflex: it imports nothing of jflex)."""

from ._checks import as_matrix as as_matrix
from ._checks import as_square as as_square
from ._checks import is_concrete as is_concrete
