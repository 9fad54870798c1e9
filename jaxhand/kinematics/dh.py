"""Denavit-Hartenberg kinematic chains: forward kinematics and geometric Jacobians in JAX.

A chain of ``n`` joints is described by one D-H row per joint. Two conventions:

* ``"standard"`` (the seed paper's eq. (1), Denavit & Hartenberg 1955 / Spong):
  ``A_i = Rot_z(theta_i) Trans_z(d_i) Trans_x(a_i) Rot_x(alpha_i)``; joint ``i`` moves about (rotates on or
  slides along) the z axis of frame ``i-1``.
* ``"modified"`` (Craig 1986): ``A_i = Rot_x(alpha_{i-1}) Trans_x(a_{i-1}) Rot_z(theta_i) Trans_z(d_i)``; row ``i``
  stores ``(a_{i-1}, alpha_{i-1}, d_i, offset_i)`` and joint ``i`` moves about the z axis of frame ``i``.

For a revolute joint ``theta_i = q_i + offset_i`` (``d_i`` fixed); for a prismatic joint ``d_i = d_i + q_i`` and
``theta_i = offset_i``. Angles are radians, lengths metres.

``frames[..., i] = base @ A_1 @ ... @ A_{i+1}`` (the frame after joint ``i``, 0-based, in the chain's base frame);
the last one is the flange. The end effector is ``frames[..., -1] @ tool``. ``base`` and ``tool`` are fixed
``[..., 4, 4]`` transforms (identity unless given).

Every parameter array may carry leading batch dimensions (``d`` of shape ``[..., n]``, ``base`` of shape
``[..., 4, 4]``): a stack of equally long chains (the hand's five fingers) is one ``DHChain`` whose FK broadcasts
against ``q [..., n]``. ``DHChain`` is a JAX pytree (arrays are leaves; ``convention`` and ``joint_types`` are
static), so it can be passed through ``jit``/``vmap``/``grad``.

The products are written out entry by entry on 3x4 affine blocks (the bottom row is always ``0 0 0 1``) rather
than as batched 4x4 ``matmul``, so XLA fuses a chain's FK into elementwise kernels. (For the hand's every-frame
output that is not enough to reach memory bandwidth on a GPU; ``HandModel.fk`` uses a Pallas kernel there.)
"""
from __future__ import annotations

from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["DHChain", "dh_matrix", "CONVENTIONS", "JOINT_TYPES"]

CONVENTIONS = ("standard", "modified")
JOINT_TYPES = ("revolute", "prismatic")
_JOINT_ALIASES = {"revolute": "revolute", "r": "revolute", "prismatic": "prismatic", "p": "prismatic"}


# ----------------------------------------------------------------------------------------------------------
# 3x4 affine blocks as tuples of 12 arrays (row-major R00 R01 R02 t0 R10 ... t2): structure of arrays so that
# every product is elementwise and fuses.
def _link_entries(theta, d, a, alpha, convention):
    return _link_entries_cs(jnp.cos(theta), jnp.sin(theta), d, a, jnp.cos(alpha), jnp.sin(alpha), convention)


def _link_entries_cs(ct, st, d, a, ca, sa, convention):
    """Link 12-tuple from cos/sin of theta and alpha."""
    zero = jnp.zeros_like(ct * ca)
    if convention == "standard":
        # eq. (1) of the seed paper.
        return (ct, -st * ca, st * sa, a * ct,
                st, ct * ca, -ct * sa, a * st,
                zero, sa + zero, ca + zero, d + zero)
    # Craig: Rot_x(alpha) Trans_x(a) Rot_z(theta) Trans_z(d).
    return (ct + zero, -st + zero, zero, a + zero,
            st * ca, ct * ca, -sa + zero, -sa * d,
            st * sa, ct * sa, ca + zero, ca * d)


def _compose(A, B):
    """Affine product A @ B of two 12-tuples."""
    out = []
    for i in range(3):
        a0, a1, a2, at = A[4 * i: 4 * i + 4]
        for j in range(3):
            out.append(a0 * B[j] + a1 * B[4 + j] + a2 * B[8 + j])
        out.append(a0 * B[3] + a1 * B[7] + a2 * B[11] + at)
    return tuple(out)


def _entries_from_matrix(T):
    return tuple(T[..., i, j] for i in range(3) for j in range(4))


def _matrix_from_entries(E):
    E = jnp.broadcast_arrays(*E)
    zero = jnp.zeros_like(E[0])
    one = jnp.ones_like(E[0])
    # One stack + reshape (not nested stacks): fewer HLO ops, about half the compile time.
    M = jnp.stack(list(E) + [zero, zero, zero, one], axis=-1)
    return M.reshape(M.shape[:-1] + (4, 4))


def _stack_entries(frames, axis=-1):
    """List of 12-tuples (broadcastable) -> one 12-tuple with the list stacked along ``axis``."""
    out = []
    for e in range(12):
        parts = jnp.broadcast_arrays(*[F[e] for F in frames])
        out.append(jnp.stack(parts, axis=axis))
    return tuple(out)


def dh_matrix(theta, d, a, alpha, convention: str = "standard"):
    """One D-H link transform.

    Args:
      theta, d, a, alpha: broadcastable float arrays (radians, metres).
      convention: ``"standard"`` (eq. (1)) or ``"modified"`` (Craig).
    Returns:
      ``[..., 4, 4]`` float array (broadcast shape of the inputs).
    Raises:
      ValueError: unknown convention.
    """
    if convention not in CONVENTIONS:
        raise ValueError(f"convention must be one of {CONVENTIONS}, got {convention!r}")
    theta, d, a, alpha = (jnp.asarray(x, dtype=jnp.result_type(float)) for x in (theta, d, a, alpha))
    return _matrix_from_entries(_link_entries(theta, d, a, alpha, convention))


def _as_float_array(x, name, n, dtype):
    arr = np.asarray(x) if not isinstance(x, jax.Array) else x
    if arr.ndim < 1 or arr.shape[-1] != n:
        raise ValueError(f"{name} must have shape [..., {n}], got {tuple(arr.shape)}")
    if not isinstance(arr, jax.Array) and not np.all(np.isfinite(arr) | np.isinf(arr)):
        raise ValueError(f"{name} contains NaN")
    return jnp.asarray(arr, dtype=dtype)


@jax.tree_util.register_pytree_node_class
class DHChain:
    """A serial chain of ``n`` revolute/prismatic joints described by D-H parameters.

    Args:
      d, a, alpha: ``[..., n]`` D-H parameters (metres, metres, radians). Leading dims stack several chains.
      offset: ``[..., n]`` joint-zero offsets (radians for revolute ``theta``, metres for prismatic ``d``... see
        module docstring: a revolute joint's ``theta = q + offset``; a prismatic joint's ``theta = offset``).
        Default zeros.
      convention: ``"standard"`` (eq. (1)) or ``"modified"`` (Craig).
      joint_types: length-``n`` sequence of ``"revolute"``/``"prismatic"`` (or ``"R"``/``"P"``); default all
        revolute. Static (shared by stacked chains).
      lower, upper: ``[..., n]`` joint limits (radians or metres); default ``-inf``/``+inf``. Used by IK.
      base: ``[..., 4, 4]`` fixed transform from the chain's reference frame to D-H frame 0 (default identity).
      tool: ``[..., 4, 4]`` fixed transform from the flange (last D-H frame) to the end effector (default identity).
      dtype: float dtype of the stored arrays (default float32, or float64 with ``jax_enable_x64``).
    Raises:
      ValueError: mismatched lengths/shapes, unknown convention or joint type, NaN parameters, lower > upper.
    """

    def __init__(self, d, a, alpha, offset=None, convention: str = "standard",
                 joint_types: Sequence[str] | None = None, lower=None, upper=None, base=None, tool=None,
                 dtype=None):
        if convention not in CONVENTIONS:
            raise ValueError(f"convention must be one of {CONVENTIONS}, got {convention!r}")
        dtype = jnp.result_type(float) if dtype is None else dtype
        d_np = np.asarray(d) if not isinstance(d, jax.Array) else d
        if d_np.ndim < 1 or d_np.shape[-1] < 1:
            raise ValueError(f"d must have shape [..., n] with n >= 1, got {tuple(d_np.shape)}")
        n = int(d_np.shape[-1])
        if joint_types is None:
            joint_types = ("revolute",) * n
        if isinstance(joint_types, str) or len(joint_types) != n:
            raise ValueError(f"joint_types must be a sequence of {n} joint types, got {joint_types!r}")
        jt = []
        for t in joint_types:
            key = str(t).lower()
            if key not in _JOINT_ALIASES:
                raise ValueError(f"joint type must be revolute/prismatic (or R/P), got {t!r}")
            jt.append(_JOINT_ALIASES[key])
        self.convention = convention
        self.joint_types = tuple(jt)
        self.d = _as_float_array(d, "d", n, dtype)
        self.a = _as_float_array(a, "a", n, dtype)
        self.alpha = _as_float_array(alpha, "alpha", n, dtype)
        self.offset = _as_float_array(np.zeros(n) if offset is None else offset, "offset", n, dtype)
        self.lower = _as_float_array(np.full(n, -np.inf) if lower is None else lower, "lower", n, dtype)
        self.upper = _as_float_array(np.full(n, np.inf) if upper is None else upper, "upper", n, dtype)
        if not isinstance(self.lower, jax.core.Tracer) and bool(jnp.any(self.lower > self.upper)):
            raise ValueError("joint limits must satisfy lower <= upper")
        for name, T in (("base", base), ("tool", tool)):
            T = jnp.eye(4, dtype=dtype) if T is None else jnp.asarray(T, dtype=dtype)
            if T.ndim < 2 or T.shape[-2:] != (4, 4):
                raise ValueError(f"{name} must have shape [..., 4, 4], got {tuple(T.shape)}")
            setattr(self, name, T)

    # -- pytree ------------------------------------------------------------------------------------------
    _LEAVES = ("d", "a", "alpha", "offset", "lower", "upper", "base", "tool")

    def tree_flatten(self):
        return tuple(getattr(self, k) for k in self._LEAVES), (self.convention, self.joint_types)

    @classmethod
    def tree_unflatten(cls, aux, leaves):
        obj = object.__new__(cls)
        obj.convention, obj.joint_types = aux
        for k, v in zip(cls._LEAVES, leaves):
            setattr(obj, k, v)
        return obj

    def replace(self, **changes) -> "DHChain":
        """A copy with some leaves (or ``convention``/``joint_types``) replaced (no validation)."""
        leaves, (conv, jt) = self.tree_flatten()
        obj = DHChain.tree_unflatten((changes.pop("convention", conv), changes.pop("joint_types", jt)), leaves)
        for k, v in changes.items():
            if k not in self._LEAVES:
                raise ValueError(f"unknown DHChain field {k!r}")
            setattr(obj, k, v)
        return obj

    # -- shapes ------------------------------------------------------------------------------------------
    @property
    def num_joints(self) -> int:
        return len(self.joint_types)

    @property
    def batch_shape(self) -> tuple:
        """Leading shape of the stacked parameter arrays (``()`` for a single chain)."""
        return tuple(self.d.shape[:-1])

    def __repr__(self):
        return (f"DHChain(n={self.num_joints}, convention={self.convention!r}, joint_types={self.joint_types}, "
                f"batch_shape={self.batch_shape})")

    def _check_q(self, q):
        q = jnp.asarray(q)
        if not jnp.issubdtype(q.dtype, jnp.floating):
            q = q.astype(self.d.dtype)
        if q.ndim < 1 or q.shape[-1] != self.num_joints:
            raise ValueError(f"q must have shape [..., {self.num_joints}] (one value per joint), "
                             f"got {tuple(q.shape)}")
        return q

    # -- kinematics --------------------------------------------------------------------------------------
    def _link_params(self, q):
        """theta, d for every joint: lists of n arrays broadcast over q's and the chain's batch dims."""
        thetas, ds = [], []
        for i, jt in enumerate(self.joint_types):
            qi = q[..., i]
            if jt == "revolute":
                thetas.append(qi + self.offset[..., i])
                ds.append(self.d[..., i] + jnp.zeros_like(qi))
            else:
                thetas.append(self.offset[..., i] + jnp.zeros_like(qi))
                ds.append(self.d[..., i] + qi)
        return thetas, ds

    def _frame_entries(self, q, parent=None):
        """12-tuples of frame 0 and of every frame after each joint; ``parent`` (12-tuple) is prepended to base."""
        thetas, ds = self._link_params(q)
        cur = _entries_from_matrix(self.base)
        if parent is not None:
            cur = _compose(parent, cur)
        frames = [cur]
        for i in range(self.num_joints):
            A = _link_entries(thetas[i], ds[i], self.a[..., i], self.alpha[..., i], self.convention)
            cur = _compose(cur, A)
            frames.append(cur)
        return frames

    def fk(self, q):
        """Frames after every joint.

        Args:
          q: ``[..., n]`` joint values (radians / metres); leading dims broadcast against ``batch_shape``.
        Returns:
          ``[..., n, 4, 4]`` transforms from the chain's reference frame (through ``base``) to the frame after
          each joint; ``[..., -1, :, :]`` is the flange (``tool`` not applied).
        Raises:
          ValueError: ``q``'s last dim is not ``n``.
        """
        q = self._check_q(q)
        frames = self._frame_entries(q)[1:]
        return _matrix_from_entries(_stack_entries(frames))

    def end_effector(self, q):
        """``[..., 4, 4]`` transform of the tool frame (``fk(q)[..., -1] @ tool``)."""
        q = self._check_q(q)
        E = _compose(self._frame_entries(q)[-1], _entries_from_matrix(self.tool))
        return _matrix_from_entries(E)

    def joint_axes(self, q):
        """Each joint's motion axis and a point on it, in the chain's reference frame.

        Returns:
          ``(z [..., n, 3], o [..., n, 3], tool_frame [..., 4, 4])``: unit axis directions, axis points, and the
          end-effector transform. Standard convention: joint i moves along z of frame i-1; modified: of frame i.
        """
        q = self._check_q(q)
        frames = self._frame_entries(q)
        tip = _compose(frames[-1], _entries_from_matrix(self.tool))
        sel = frames[:-1] if self.convention == "standard" else frames[1:]
        z = jnp.stack([jnp.stack(jnp.broadcast_arrays(E[2], E[6], E[10]), -1) for E in sel], -2)
        o = jnp.stack([jnp.stack(jnp.broadcast_arrays(E[3], E[7], E[11]), -1) for E in sel], -2)
        return z, o, _matrix_from_entries(tip)

    def jacobian(self, q):
        """Analytic geometric Jacobian of the end effector (tool frame origin), in the chain's reference frame.

        Args:
          q: ``[..., n]``.
        Returns:
          ``[..., 6, n]``: rows 0-2 linear velocity (m per unit joint motion), rows 3-5 angular velocity (rad per
          unit). Revolute column: ``[z x (p - o); z]``; prismatic column: ``[z; 0]``.
        """
        z, o, tip = self.joint_axes(q)
        p = tip[..., None, :3, 3]
        lin_r = jnp.cross(z, p - o)
        rev = jnp.array([jt == "revolute" for jt in self.joint_types])[:, None]
        lin = jnp.where(rev, lin_r, z)
        ang = jnp.where(rev, z, jnp.zeros_like(z))
        return jnp.swapaxes(jnp.concatenate([lin, ang], axis=-1), -1, -2)

    def split_transforms(self):
        """Per-joint fixed parts for tree formats (URDF, MJCF): ``A_i(q) = pre_i @ J(q_i) @ post_i``.

        ``J`` is ``Rot_z(q)`` (revolute) or ``Trans_z(q)`` (prismatic) about/along the local z axis. A URDF/MJCF
        joint ``i`` then sits at ``post_{i-1} @ pre_i`` in its parent link (``post_{-1} = base``) with axis
        ``(0, 0, 1)``, and the end effector at ``post_{n-1} @ tool`` in the last link.

        Returns:
          ``(pre, post)``: NumPy float64 ``[..., n, 4, 4]`` each.
        """
        d, a, al, off = (np.asarray(x, np.float64) for x in (self.d, self.a, self.alpha, self.offset))
        pre, post = [], []

        def rz(t):
            return _np_dh(t, 0.0 * t, 0.0 * t, 0.0 * t)

        def tz(z):
            return _np_dh(0.0 * z, z, 0.0 * z, 0.0 * z)

        for i, jt in enumerate(self.joint_types):
            rx_tx = _np_dh(0.0 * a[..., i], 0.0 * a[..., i], a[..., i], al[..., i])  # Tx(a) Rx(alpha)
            if self.convention == "standard":
                if jt == "revolute":
                    p, s = np.broadcast_to(np.eye(4), rx_tx.shape), rz(off[..., i]) @ tz(d[..., i]) @ rx_tx
                else:
                    p, s = rz(off[..., i]), tz(d[..., i]) @ rx_tx
            else:
                rx_then_tx = _np_rx(al[..., i]) @ _np_tx(a[..., i])
                if jt == "revolute":
                    p, s = rx_then_tx, rz(off[..., i]) @ tz(d[..., i])
                else:
                    p, s = rx_then_tx @ rz(off[..., i]), tz(d[..., i])
            pre.append(np.array(p))
            post.append(np.array(s))
        return np.stack(pre, axis=-3), np.stack(post, axis=-3)


def _np_dh(theta, d, a, alpha):
    ct, st, ca, sa = np.cos(theta), np.sin(theta), np.cos(alpha), np.sin(alpha)
    z, o = np.zeros_like(ct), np.ones_like(ct)
    return np.stack([np.stack([ct, -st * ca, st * sa, a * ct], -1),
                     np.stack([st, ct * ca, -ct * sa, a * st], -1),
                     np.stack([z, sa, ca, d], -1),
                     np.stack([z, z, z, o], -1)], -2)


def _np_rx(alpha):
    z = np.zeros_like(alpha)
    return _np_dh(z, z, z, alpha)


def _np_tx(a):
    z = np.zeros_like(a)
    return _np_dh(z, z, a, z)
