"""COMPleib: the 66 plants with at most 20 states of the standard test set of fixed-order design.

F. Leibfritz, *COMPleib: COnstraint Matrix-optimization Problem library, a collection of test examples for
nonlinear semidefinite programs, control system design and related problems*, v1.1 (2005). Each plant was
produced by the library's own ``COMPleib.m`` (v1.1, 09.03.2005) and saved as float64; ``data/README.md``
gives the conventions (B, C are the control input and the measurement; cross terms, D11 != 0 and singular
D12^T D12 occur).

    >>> import jflex
    >>> plant = jflex.compleib.load("HE1")
"""

from ._load import info as info
from ._load import load as load
from ._load import names as names
