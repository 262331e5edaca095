"""Rotation curves through keyframes, all with one interface (`AbstractCurve`).

Closed-form curves: `piecewise_slerp` (C0), `squad` (C1), `catmull_rom` (C1),
`bspline` (C2, approximating); and `fit_minimal_acceleration`, the interpolating
curve of least angular acceleration (C2), found with optimistix, and `search_turns`,
a search over the ways round it takes between keys. `energy(curve)` is the integral
of the squared angular acceleration.
"""

from ._banded import BlockTridiagonal as BlockTridiagonal
from ._banded import BlockTridiagonalNormal as BlockTridiagonalNormal
from ._bspline import BSpline as BSpline
from ._bspline import bspline as bspline
from ._classic import CatmullRom as CatmullRom
from ._classic import PiecewiseSlerp as PiecewiseSlerp
from ._classic import Squad as Squad
from ._classic import catmull_rom as catmull_rom
from ._classic import piecewise_slerp as piecewise_slerp
from ._classic import squad as squad
from ._compile import compiler_options as compiler_options
from ._curve import AbstractCurve as AbstractCurve
from ._curve import energy as energy
from ._minimal import MinimalAcceleration as MinimalAcceleration
from ._minimal import default_solver as default_solver
from ._minimal import fit_minimal_acceleration as fit_minimal_acceleration
from ._newton import BlockNewton as BlockNewton
from ._turns import search_turns as search_turns
