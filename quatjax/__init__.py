"""quatjax: differentiable quaternions, rotations and rotation curves for JAX.

Conventions (the same in every function):

- A quaternion is an array `(..., 4)`, scalar first, `[w, x, y, z]`, Hamilton
  algebra (`ij = k`); unit quaternions are rotations, `q` and `-q` the same one.
- Rotations are active: `rotate(q, v) = q (0, v) q*` and `to_matrix(q) @ v`.
- `multiply(p, q)` applies `q` first, then `p`.
- Rotation vectors are `axis * angle` in radians; Euler `seq` strings follow
  SciPy (lower case extrinsic, upper case intrinsic).
"""

from ._algebra import conjugate as conjugate
from ._algebra import dot as dot
from ._algebra import identity as identity
from ._algebra import inverse as inverse
from ._algebra import multiply as multiply
from ._algebra import norm as norm
from ._algebra import normalize as normalize
from ._base import Quaternion as Quaternion
from ._conversions import from_euler as from_euler
from ._conversions import from_matrix as from_matrix
from ._conversions import from_xyzw as from_xyzw
from ._conversions import to_euler as to_euler
from ._conversions import to_matrix as to_matrix
from ._conversions import to_xyzw as to_xyzw
from ._expmap import angle as angle
from ._expmap import distance as distance
from ._expmap import exp as exp
from ._expmap import from_axis_angle as from_axis_angle
from ._expmap import from_rotvec as from_rotvec
from ._expmap import log as log
from ._expmap import power as power
from ._expmap import to_axis_angle as to_axis_angle
from ._expmap import to_rotvec as to_rotvec
from ._integrate import integrate_angular_velocity as integrate_angular_velocity
from ._interpolation import lerp as lerp
from ._interpolation import nlerp as nlerp
from ._interpolation import slerp as slerp
from ._jacobians import left_jacobian as left_jacobian
from ._jacobians import left_jacobian_inverse as left_jacobian_inverse
from ._jacobians import right_jacobian as right_jacobian
from ._jacobians import right_jacobian_inverse as right_jacobian_inverse
from ._rotations import align_vectors as align_vectors
from ._rotations import canonicalize as canonicalize
from ._rotations import from_two_vectors as from_two_vectors
from ._rotations import mean as mean
from ._rotations import random as random
from ._rotations import rotate as rotate

__version__ = "0.1.0"
