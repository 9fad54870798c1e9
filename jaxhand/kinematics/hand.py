"""The seed paper's 21-DOF humanoid hand as D-H chains: ``paper_hand``, ``HandModel``, ``two_hand_rig``.

Joint layout (``q [..., 21]``, radians)::

    q[0]                 wrist flexion(+)/extension(-)
    q[1 + 4f + k]        finger f = 0 thumb, 1 index, 2 middle, 3 ring, 4 little;
                         knuckle k = 0 base (abduction), 1 first, 2 second, 3 third (flexion)

Limits: Table 2 of the seed (degrees there, radians here), all ``[0, x]``: flexion > 0 curls toward the palm;
abduction > 0 spreads (index and middle toward the thumb, ring and little away from it; the thumb's base lifts
the thumb out of the palm plane, palmar abduction, for opposition). Wrist ``[-60, 60]`` degrees (our choice).

Frames (right hand; the left is its mirror image through the base x-z plane, still right-handed):
hand base frame = forearm-fixed frame at the wrist joint centre, x distal (toward the fingers), z volar (out of
the palm), y = z x x (toward the little finger for the right hand, toward the thumb for the left).
The palm frame coincides with the base frame at ``q[0] = 0``.

What an MJCF/URDF builder consumes (all attributes of ``HandModel``; ``jaxhand.kinematics.dh`` documents ``DHChain``):

* ``hand.mount``        ``[4, 4]`` parent (world / rig) <- hand base; identity for ``paper_hand``.
* ``hand.wrist``        ``DHChain`` with 1 revolute joint: ``wrist.base`` = hand base <- wrist D-H frame 0,
                        D-H row ``(wrist.d, wrist.a, wrist.alpha, wrist.offset)`` ``[1]``, ``wrist.tool`` = wrist
                        D-H frame 1 <- palm frame. So ``T_base_palm(q0) = wrist.end_effector(q0[None])``.
* ``hand.fingers``      ONE stacked ``DHChain`` with batch shape ``[5]`` (thumb..little) and 4 revolute joints:
                        ``fingers.d, .a, .alpha, .offset, .lower, .upper`` ``[5, 4]``; ``fingers.convention``
                        (``"standard"``, eq. (1)); ``fingers.base`` ``[5, 4, 4]`` = ``T_palm_fingerbase[f]`` (palm
                        <- finger D-H frame 0; its z axis is the abduction axis); ``fingers.tool`` ``[5, 4, 4]`` =
                        flange (D-H frame 4, at the distal joint's end) <- fingertip frame (identity here: the
                        tip is the end of the distal segment, ``a[f, 3]`` past the third joint).
* ``hand.joint_names`` (21), ``hand.lower`` / ``hand.upper`` ``[21]``, ``hand.finger_names``, ``hand.side``.
* ``hand.body_tree()``  the same chain as a list of bodies (parent, fixed transform, joint axis, limits) in
                        the URDF/MJCF form ``A_i(q) = pre_i Rot_z(q_i) post_i`` (see ``DHChain.split_transforms``).

Composition (every transform ``T_a_b`` maps points in b to a)::

    T_base_palm(q0)        = wrist.base @ A_w(q0) @ wrist.tool
    T_base_joint[f, k](q)  = T_base_palm(q0) @ fingers.base[f] @ A_f1(q_f1) @ ... @ A_f(k+1)(q_f(k+1))
    T_base_tip[f](q)       = T_base_joint[f, 3](q) @ fingers.tool[f]
    hand.fk(q).frames      = mount @ [A_w-frame after the wrist joint, T_base_joint[0,0..3], ..., T_base_joint[4,3]]

The 21st joint and the 22nd steering gear. The paper gives 21 DOF and 22 steering gears per hand but lists
only the 20 finger knuckles of Table 2. We take the 21st DOF to be the wrist flexion/extension joint (the hand
must pitch over an object when "the humanoid robotic hand can move to the top of the detected object"), and
the 22nd gear to be a second servo ganged on that same wrist axis: the wrist carries the whole hand's weight
and torque, so it is driven by a pair of gears in tandem, which adds an actuator but no degree of freedom.

Link lengths: adult hand anthropometry, Buchholz, Armstrong & Goldstein (1992), "Anthropometric data for
describing the kinematics of the human hand", Ergonomics 35(3):261-273 (doi:10.1080/00140139208967812), whose
models predict kinematic segment lengths from external hand length HL and place the MCP / CMC joints relative to
the distal wrist crease (that much is from its abstract). The ratios used (segment length as a fraction of HL:
thumb metacarpal .251, proximal .196, distal .158; index .374 / .265 / .143 / .097; middle .373 / .277 / .170 /
.108; ring .336 / .259 / .165 / .107; little .295 / .206 / .117 / .093) are the widely quoted values of its
table, entered from memory: a search of public pages on 2026-12-13 found the paper but not the table, so they
are unverified against it. HL = 0.19 m (a typical adult; wrist crease to middle fingertip). The metacarpals lie inside the palm, so they place the
finger bases (MCP joints) at ``x = HL (0.072 + metacarpal)`` (0.072 HL is the crease-to-CMC distance that makes
the middle ray sum to HL), at a 19 mm spacing across the palm (a 76 mm palm breadth at the MCP heads). The
thumb's CMC joint sits radially and volarly near the wrist; its first segment is the thumb metacarpal, rotated
35 degrees radially from the fingers, tilted 25 degrees volar and pronated 40 degrees about its own axis so that
flexing it sweeps the tip across the palm into the fingers' flexion planes (opposition).

Every function is jit/vmap/grad-able; shapes are static.
"""
from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from jaxhand.kinematics.dh import DHChain, _compose, _entries_from_matrix, _link_entries_cs, _matrix_from_entries, _stack_entries

__all__ = ["HandModel", "FKResult", "paper_hand", "TwoHandRig", "two_hand_rig", "FINGER_NAMES",
           "KNUCKLE_NAMES", "TABLE2_DEG", "HAND_LENGTH", "SEGMENT_RATIOS", "FK_METHODS"]

FK_METHODS = ("auto", "pallas", "staged", "unrolled", "cs")

FINGER_NAMES = ("thumb", "index", "middle", "ring", "little")
KNUCKLE_NAMES = ("base", "first", "second", "third")
# Table 2 of the seed paper: [finger][knuckle] = (lower, upper) degrees.
TABLE2_DEG = (
    ((0, 80), (0, 80), (0, 90), (0, 80)),
    ((0, 40), (0, 90), (0, 108), (0, 90)),
    ((0, 20), (0, 90), (0, 108), (0, 90)),
    ((0, 20), (0, 90), (0, 108), (0, 90)),
    ((0, 20), (0, 90), (0, 108), (0, 90)),
)
WRIST_LIMITS_DEG = (-60.0, 60.0)
HAND_LENGTH = 0.19
# Buchholz et al. 1992 (its table of segment length / hand length; values unverified, module docstring):
# (metacarpal, proximal, middle, distal);
# the thumb has no middle phalanx.
SEGMENT_RATIOS = {
    "thumb": (0.251, 0.196, None, 0.158),
    "index": (0.374, 0.265, 0.143, 0.097),
    "middle": (0.373, 0.277, 0.170, 0.108),
    "ring": (0.336, 0.259, 0.165, 0.107),
    "little": (0.295, 0.206, 0.117, 0.093),
}
_CARPAL = 0.072          # crease -> CMC row, fraction of HL
_MCP_Y = (-0.0285, -0.0095, 0.0095, 0.0285)   # index..little across the palm (right hand), metres
_THUMB_CMC = (0.022, -0.024, 0.012)           # right hand, metres
_THUMB_RADIAL_DEG, _THUMB_VOLAR_DEG, _THUMB_PRONATION_DEG = 35.0, 25.0, 40.0

_M = np.diag([1.0, -1.0, 1.0, 1.0])   # reflection through the base x-z plane
_D = np.diag([1.0, 1.0, -1.0, 1.0])   # z flip of a D-H frame (keeps the D-H structure with alpha -> -alpha)


def _rot(axis, ang):
    axis = np.asarray(axis, np.float64) / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(ang) * K + (1 - math.cos(ang)) * K @ K


def _frame(R, t):
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def _right_hand_tables(hand_length):
    """Right-hand D-H tables (float64 NumPy)."""
    HL = hand_length
    # Wrist: D-H frame 0 has x distal and z = -y (the flexion axis), so +q tilts the palm volarly.
    wrist = dict(d=[0.0], a=[0.0], alpha=[0.0], offset=[0.0],
                 lower=[math.radians(WRIST_LIMITS_DEG[0])], upper=[math.radians(WRIST_LIMITS_DEG[1])],
                 base=_frame(_rot([1, 0, 0], math.pi / 2), [0, 0, 0]),
                 tool=_frame(_rot([1, 0, 0], -math.pi / 2), [0, 0, 0]))
    d = np.zeros((5, 4))
    a = np.zeros((5, 4))
    alpha = np.zeros((5, 4))
    bases = np.zeros((5, 4, 4))
    for f, name in enumerate(FINGER_NAMES):
        meta, prox, mid, dist = SEGMENT_RATIOS[name]
        if name == "thumb":
            a[f] = [0.0, meta * HL, prox * HL, dist * HL]
            br, bv = math.radians(_THUMB_RADIAL_DEG), math.radians(_THUMB_VOLAR_DEG)
            x0 = np.array([math.cos(br) * math.cos(bv), -math.sin(br) * math.cos(bv), math.sin(bv)])
            n = np.array([0.0, 0.0, 1.0])
            y0 = n - (n @ x0) * x0
            y0 /= np.linalg.norm(y0)
            z0 = np.cross(x0, y0)
            R = np.stack([x0, y0, z0], axis=1)
            # Pronation about the metacarpal: tilts the flexion direction (-z0) toward the palm.
            R = _rot(x0, math.radians(_THUMB_PRONATION_DEG)) @ R
            bases[f] = _frame(R, _THUMB_CMC)
            alpha[f, 0] = -math.pi / 2
        else:
            a[f] = [0.0, prox * HL, mid * HL, dist * HL]
            radial_positive = name in ("index", "middle")
            s = -1.0 if radial_positive else 1.0
            # y0 = direction of positive abduction; z0 = x0 x y0 is then dorsal (radial) or volar (ulnar), and
            # alpha = s * 90 deg makes y1 volar so positive flexion curls toward the palm either way.
            R = np.array([[1.0, 0, 0], [0, s, 0], [0, 0, s]])
            bases[f] = _frame(R, [HL * (_CARPAL + meta), _MCP_Y[f - 1], 0.0])
            alpha[f, 0] = s * math.pi / 2
    lim = np.radians(np.asarray(TABLE2_DEG, np.float64))
    fingers = dict(d=d, a=a, alpha=alpha, offset=np.zeros((5, 4)), lower=lim[..., 0], upper=lim[..., 1],
                   base=bases, tool=np.broadcast_to(np.eye(4), (5, 4, 4)).copy())
    return wrist, fingers


def _mirror_tables(wrist, fingers):
    """Left hand: points p -> M p; D-H frames T -> M T D (alpha, d negated), the palm frame P -> M P M."""
    w = dict(wrist)
    w["base"] = _M @ wrist["base"] @ _D
    w["tool"] = _D @ wrist["tool"] @ _M
    w["alpha"] = [-x for x in wrist["alpha"]]
    w["d"] = [-x for x in wrist["d"]]
    f = dict(fingers)
    f["base"] = _M @ fingers["base"] @ _D
    f["tool"] = _D @ fingers["tool"] @ _D
    f["alpha"] = -fingers["alpha"]
    f["d"] = -fingers["d"]
    return w, f


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class FKResult:
    """Hand FK output (leading dims ``...`` of ``q``; float, metres).

    frames:     ``[..., 21, 4, 4]`` frame after every joint (order of ``q``), in ``mount``'s parent frame.
    fingertips: ``[..., 5, 3]`` fingertip positions (thumb..little).
    tips:       ``[..., 5, 4, 4]`` full fingertip frames (``frames[..., 4 + 4f] @ fingers.tool[f]``).
    palm:       ``[..., 4, 4]`` palm frame.
    """
    frames: jax.Array
    fingertips: jax.Array
    tips: jax.Array
    palm: jax.Array


@jax.tree_util.register_pytree_node_class
class HandModel:
    """A 21-DOF hand: one wrist joint then five 4-joint fingers. See the module docstring for the attributes.

    Args:
      wrist: ``DHChain`` with 1 joint (its ``tool`` is the wrist -> palm transform).
      fingers: ``DHChain`` with batch shape ``[5]`` and 4 joints (``base`` = palm -> finger base).
      mount: ``[4, 4]`` parent <- hand base (identity default).
      side: ``"right"`` or ``"left"``.
    Raises:
      ValueError: wrong chain shapes or side.
    """

    def __init__(self, wrist: DHChain, fingers: DHChain, mount=None, side: str = "right",
                 hand_length: float = HAND_LENGTH):
        if wrist.num_joints != 1 or wrist.batch_shape != ():
            raise ValueError(f"wrist must be a single chain with 1 joint, got {wrist!r}")
        if fingers.num_joints != 4 or fingers.batch_shape != (5,):
            raise ValueError(f"fingers must be a [5]-stacked chain with 4 joints, got {fingers!r}")
        if side not in ("right", "left"):
            raise ValueError(f"side must be 'right' or 'left', got {side!r}")
        self.wrist, self.fingers = wrist, fingers
        self.mount = jnp.eye(4, dtype=wrist.d.dtype) if mount is None else jnp.asarray(mount, wrist.d.dtype)
        if self.mount.shape != (4, 4):
            raise ValueError(f"mount must be [4, 4], got {self.mount.shape}")
        self.side, self.hand_length = side, float(hand_length)

    def tree_flatten(self):
        return (self.wrist, self.fingers, self.mount), (self.side, self.hand_length)

    @classmethod
    def tree_unflatten(cls, aux, leaves):
        obj = object.__new__(cls)
        obj.wrist, obj.fingers, obj.mount = leaves
        obj.side, obj.hand_length = aux
        return obj

    def replace(self, **changes) -> "HandModel":
        obj = HandModel.tree_unflatten((self.side, self.hand_length), (self.wrist, self.fingers, self.mount))
        for k, v in changes.items():
            if k not in ("wrist", "fingers", "mount", "side", "hand_length"):
                raise ValueError(f"unknown HandModel field {k!r}")
            setattr(obj, k, v)
        return obj

    def __repr__(self):
        return f"HandModel(side={self.side!r}, dof={self.num_dof}, hand_length={self.hand_length})"

    # -- static description ------------------------------------------------------------------------------
    num_dof = 21
    finger_names = FINGER_NAMES
    knuckle_names = KNUCKLE_NAMES

    @property
    def joint_names(self) -> tuple:
        """21 names: ``"wrist"`` then ``"{finger}_{knuckle}"``."""
        return ("wrist",) + tuple(f"{f}_{k}" for f in FINGER_NAMES for k in KNUCKLE_NAMES)

    @property
    def lower(self):
        """``[21]`` lower joint limits, radians."""
        return jnp.concatenate([self.wrist.lower, self.fingers.lower.reshape(-1)])

    @property
    def upper(self):
        """``[21]`` upper joint limits, radians."""
        return jnp.concatenate([self.wrist.upper, self.fingers.upper.reshape(-1)])

    def check_q(self, q):
        q = jnp.asarray(q)
        if not jnp.issubdtype(q.dtype, jnp.floating):
            q = q.astype(self.wrist.d.dtype)
        if q.ndim < 1 or q.shape[-1] != 21:
            raise ValueError(f"q must have shape [..., 21] (wrist + 5 fingers x 4 joints), got {tuple(q.shape)}")
        return q

    # -- kinematics --------------------------------------------------------------------------------------
    def _entries(self, q):
        """12-tuples: wrist frame [...], palm [...], finger frames list of 5 (frame0..frame4) [..., 5]."""
        q = self.check_q(q)
        mount = _entries_from_matrix(self.mount)
        wf = self.wrist._frame_entries(q[..., 0:1], parent=mount)
        palm = _compose(wf[1], _entries_from_matrix(self.wrist.tool))
        qf = q[..., 1:].reshape(q.shape[:-1] + (5, 4))
        ff = self.fingers._frame_entries(qf, parent=tuple(e[..., None] for e in palm))
        return wf, palm, ff

    def fk(self, q, method: str = "auto") -> FKResult:
        """Forward kinematics of every joint frame and the fingertips (fingers vectorized as one chain).

        Args:
          q: ``[..., 21]`` joint angles, radians (layout in the module docstring). Not clipped to the limits.
          method: how ``.frames`` is computed (same result, to float32 rounding; speed in BENCHMARKS.md):

            * ``"auto"`` (default): ``"pallas"`` where the computation runs on an NVIDIA GPU, ``"staged"``
              elsewhere (chosen at lowering time with ``lax.platform_dependent``, so a CPU-placed jit on a GPU
              machine gets the CPU path). Hands that are not float32, have a prismatic joint or use the modified
              convention use ``"staged"`` (the kernel is tested for the paper's standard-convention hand only).
            * ``"pallas"``: one Pallas (Triton) kernel, one thread per hand, that keeps every frame in registers,
              computes each frame from its parent once (21 sin/cos pairs per hand) and writes each 4x4 frame as one
              contiguous 64-byte row; on a non-GPU backend the same kernel runs in Pallas interpret mode (slow;
              for tests). Differentiable (its JVP is the ``"staged"`` one) and vmappable. H200, batch 1M:
              0.98e9-1.04e9 hands/s (1.3-1.4 TB/s written), 4.9x ``"staged"`` in the same run.
            * ``"staged"``: a ``lax.scan`` over the four finger links with sin/cos computed once up front, so no
              fusion re-evaluates them; each level is materialized. Fastest on CPU (9x ``"unrolled"`` at 1k).
            * ``"unrolled"`` (the four finger links written out; XLA fuses the whole FK but then recomputes
              the transcendental chain inside every output entry) or ``"cs"`` (all 21 cos/sin computed once
              and materialized through an exact identity matmul, which XLA cannot fuse into its consumers, then
              the unrolled products).

            ``.fingertips``, ``.tips`` and ``.palm`` are always computed by fused XLA code (``"staged"``'s), so
            a caller that uses only them (IK) never pays for the frames: the unused frames are dead code.
        Returns:
          ``FKResult`` (``.frames [..., 21, 4, 4]``, ``.fingertips [..., 5, 3]``, ``.tips``, ``.palm``).
        Raises:
          ValueError: ``q`` does not end in 21, or unknown method.
        """
        if method not in FK_METHODS:
            raise ValueError(f"method must be one of {FK_METHODS}, got {method!r}")
        # Through one jit (cached per hand structure, shape, dtype and method): called eagerly, the scan and
        # the platform-dependent kernel choice were traced and compiled anew on every call (2 s on a CPU);
        # inside a caller's jit, vmap or grad the nested jit is inlined.
        return _fk_jit(self, self.check_q(q), method)

    def _fk(self, q, method: str) -> FKResult:
        if method in ("auto", "pallas"):
            if not self._pallas_ok(q):
                return self._fk(q, "staged")
            res = self._fk_staged(q)
            frames = _pallas_frames(self, q, method == "auto")
            return dataclasses.replace(res, frames=frames)
        if method == "staged":
            if all(t == "revolute" for t in self.fingers.joint_types):
                return self._fk_staged(q)
            method = "unrolled"
        if method == "cs":
            return self._fk_cs(q)
        wf, palm, ff = self._entries(q)
        lead = jnp.broadcast_shapes(*(e.shape for E in ff for e in E))[:-1]
        fingers = _stack_entries(ff[1:])                                   # 12 x [..., 5, 4]
        ents = []
        for e in range(12):
            w = jnp.broadcast_to(wf[1][e], lead)[..., None]
            f = jnp.broadcast_to(fingers[e], lead + (5, 4)).reshape(lead + (20,))
            ents.append(jnp.concatenate([w, f], axis=-1))
        frames = _matrix_from_entries(ents)                                # [..., 21, 4, 4]
        tips = _matrix_from_entries(_compose(ff[-1], _entries_from_matrix(self.fingers.tool)))
        return FKResult(frames=frames, fingertips=tips[..., :3, 3], tips=tips,
                        palm=jnp.broadcast_to(_matrix_from_entries(palm), lead + (4, 4)))

    def _pallas_ok(self, q) -> bool:
        """The kernel's assumptions: float32 everywhere, all revolute joints, standard-convention D-H rows."""
        dtypes = {q.dtype} | {x.dtype for x in jax.tree.leaves(self)}
        return (dtypes == {jnp.dtype(jnp.float32)}
                and self.wrist.convention == self.fingers.convention == "standard"
                and all(t == "revolute" for t in self.wrist.joint_types + self.fingers.joint_types))

    def _fk_cs(self, q) -> FKResult:
        q = self.check_q(q)
        if any(t != "revolute" for t in self.wrist.joint_types + self.fingers.joint_types):
            return self.fk(q)
        lead = q.shape[:-1]
        W, F = self.wrist, self.fingers
        theta = q + jnp.concatenate([W.offset, F.offset.reshape(-1)])
        cs = jnp.concatenate([jnp.cos(theta), jnp.sin(theta)], axis=-1)               # [..., 42]
        # XLA would otherwise re-evaluate every cos/sin inside each of the 336 output entries' fusions; a dot
        # is never fused into its consumers, and x @ I is exact in float32 at HIGHEST precision.
        cs = jnp.matmul(cs, jnp.eye(42, dtype=cs.dtype), precision=jax.lax.Precision.HIGHEST)
        c, s_ = cs[..., :21], cs[..., 21:]
        mount = _entries_from_matrix(self.mount)
        Aw = _link_entries_cs(c[..., 0], s_[..., 0], W.d[0], W.a[0], jnp.cos(W.alpha[0]), jnp.sin(W.alpha[0]),
                              W.convention)
        wf1 = _compose(_compose(mount, _entries_from_matrix(W.base)), Aw)
        palm = _compose(wf1, _entries_from_matrix(W.tool))
        cur = _compose(tuple(e[..., None] for e in palm), _entries_from_matrix(F.base))
        cf = c[..., 1:].reshape(lead + (5, 4))
        sf = s_[..., 1:].reshape(lead + (5, 4))
        ff = []
        for k in range(4):
            A = _link_entries_cs(cf[..., k], sf[..., k], F.d[:, k], F.a[:, k], jnp.cos(F.alpha[:, k]),
                                 jnp.sin(F.alpha[:, k]), F.convention)
            cur = _compose(cur, A)
            ff.append(cur)
        fingers = _stack_entries(ff)
        ents = []
        for e in range(12):
            w = jnp.broadcast_to(wf1[e], lead)[..., None]
            f = jnp.broadcast_to(fingers[e], lead + (5, 4)).reshape(lead + (20,))
            ents.append(jnp.concatenate([w, f], axis=-1))
        tips = _matrix_from_entries(_compose(cur, _entries_from_matrix(F.tool)))
        return FKResult(frames=_matrix_from_entries(ents), fingertips=tips[..., :3, 3], tips=tips,
                        palm=jnp.broadcast_to(_matrix_from_entries(palm), lead + (4, 4)))

    def _fk_staged(self, q) -> FKResult:
        q = self.check_q(q)
        lead = q.shape[:-1]
        F = self.fingers
        mount = _entries_from_matrix(self.mount)
        wf = self.wrist._frame_entries(q[..., 0:1], parent=mount)
        palm = _compose(wf[1], _entries_from_matrix(self.wrist.tool))
        base = _compose(tuple(e[..., None] for e in palm), _entries_from_matrix(F.base))
        base = tuple(jnp.broadcast_to(e, lead + (5,)) for e in base)
        thetas, ds = F._link_params(q[..., 1:].reshape(lead + (5, 4)))
        xs = dict(ct=jnp.stack([jnp.cos(t) for t in thetas]), st=jnp.stack([jnp.sin(t) for t in thetas]),
                  d=jnp.stack([jnp.broadcast_to(x, lead + (5,)) for x in ds]),
                  a=jnp.moveaxis(F.a, -1, 0), ca=jnp.moveaxis(jnp.cos(F.alpha), -1, 0),
                  sa=jnp.moveaxis(jnp.sin(F.alpha), -1, 0))
        conv = F.convention

        def level(carry, x):
            A = _link_entries_cs(x["ct"], x["st"], x["d"], x["a"], x["ca"], x["sa"], conv)
            new = tuple(jnp.broadcast_to(e, lead + (5,)) for e in _compose(carry, A))
            return new, new

        last, ys = jax.lax.scan(level, base, xs)                           # ys: 12 x [4, ..., 5]
        ents = []
        for e in range(12):
            w = jnp.broadcast_to(wf[1][e], lead)[..., None]
            f = jnp.moveaxis(ys[e], 0, -1).reshape(lead + (20,))
            ents.append(jnp.concatenate([w, f], axis=-1))
        tips = _matrix_from_entries(_compose(last, _entries_from_matrix(F.tool)))
        return FKResult(frames=_matrix_from_entries(ents), fingertips=tips[..., :3, 3], tips=tips,
                        palm=jnp.broadcast_to(_matrix_from_entries(palm), lead + (4, 4)))

    def fingertips(self, q):
        """``[..., 5, 3]`` fingertip positions only (cheaper than ``fk``)."""
        _, _, ff = self._entries(q)
        E = _compose(ff[-1], _entries_from_matrix(self.fingers.tool))
        return jnp.stack(jnp.broadcast_arrays(E[3], E[7], E[11]), axis=-1)

    def joint_axes(self, q):
        """Joint axes and axis points in the mount's parent frame.

        Returns:
          ``(z [..., 21, 3], o [..., 21, 3])`` unit axes and points on them (order of ``q``).
        """
        wf, palm, ff = self._entries(q)
        zw = jnp.stack([wf[0][2], wf[0][6], wf[0][10]], -1)
        ow = jnp.stack([wf[0][3], wf[0][7], wf[0][11]], -1)
        lead = jnp.broadcast_shapes(*(e.shape for e in ff[1]))[:-1]
        zs, os_ = [], []
        for E in ff[:-1]:      # standard convention: joint k moves about z of frame k-1
            zs.append(jnp.stack(jnp.broadcast_arrays(E[2], E[6], E[10]), -1))
            os_.append(jnp.stack(jnp.broadcast_arrays(E[3], E[7], E[11]), -1))
        zf = jnp.stack(zs, -2).reshape(lead + (20, 3))
        of = jnp.stack(os_, -2).reshape(lead + (20, 3))
        z = jnp.concatenate([jnp.broadcast_to(zw, lead + (3,))[..., None, :], zf], -2)
        o = jnp.concatenate([jnp.broadcast_to(ow, lead + (3,))[..., None, :], of], -2)
        return z, o

    def finger_jacobians(self, q):
        """Analytic geometric Jacobian of each fingertip w.r.t. its own joints.

        Args:
          q: ``[..., 21]``.
        Returns:
          ``[..., 5, 6, 5]``: rows linear (3) then angular (3) velocity; columns (wrist, base, first, second,
          third) of that finger, in the mount's parent frame.
        """
        if self.fingers.convention != "standard":
            raise ValueError("HandModel.finger_jacobians assumes standard-convention finger chains")
        z, o = self.joint_axes(q)
        p = self.fingertips(q)                                  # [..., 5, 3]
        lead = p.shape[:-2]
        zf = z[..., 1:, :].reshape(lead + (5, 4, 3))
        of = o[..., 1:, :].reshape(lead + (5, 4, 3))
        zw = jnp.broadcast_to(z[..., None, 0:1, :], lead + (5, 1, 3))
        ow = jnp.broadcast_to(o[..., None, 0:1, :], lead + (5, 1, 3))
        zz = jnp.concatenate([zw, zf], -2)                      # [..., 5, 5, 3]
        oo = jnp.concatenate([ow, of], -2)
        lin = jnp.cross(zz, p[..., None, :] - oo)
        return jnp.swapaxes(jnp.concatenate([lin, zz], -1), -1, -2)

    def fingertip_jacobian(self, q):
        """``[..., 5, 3, 21]`` d fingertip / d q (zeros where a joint does not move a finger)."""
        Jf = self.finger_jacobians(q)[..., :3, :]              # [..., 5, 3, 5]
        lead = Jf.shape[:-3]
        eye = jnp.eye(5, dtype=Jf.dtype)
        fingers = (Jf[..., None, 1:] * eye[:, None, :, None]).reshape(lead + (5, 3, 20))
        return jnp.concatenate([Jf[..., 0:1], fingers], axis=-1)

    # -- tree form for URDF / MJCF ----------------------------------------------------------------------
    def body_tree(self, prefix: str = "") -> list[dict]:
        """The hand as a kinematic tree (float64 NumPy), the form URDF and MJCF use (:func:`body_tree`)."""
        return body_tree(self, prefix)


def body_tree(hand, prefix: str = "") -> list[dict]:
    """``hand`` as a kinematic tree (float64 NumPy), the form URDF and MJCF use.

    Returns a list of dicts in parent-before-child order with keys ``name`` (link/body), ``parent`` (``None``
    for the base), ``T`` (``[4, 4]`` parent link <- this link's frame at q = 0; the joint, if any, sits at
    this frame's origin), ``joint`` (joint name or ``None`` for fixed), ``axis`` ((0, 0, 1): joints move
    about the local z axis), ``range`` ((lower, upper) radians or ``None``), ``q_index`` (index into q or
    ``None``). Links: ``{prefix}base``, ``wrist_link``, ``palm``, ``{finger}_link{0..3}`` (the link after
    each joint), ``{finger}_tip`` (fixed fingertip frame). Link frames: the link after joint i is D-H frame
    i-1 rotated by ``q_i`` about its z (``pre``/``post`` of ``DHChain.split_transforms``).
    """
    P = prefix
    lo = np.asarray(hand.lower, np.float64)
    hi = np.asarray(hand.upper, np.float64)
    wpre, wpost = hand.wrist.split_transforms()
    fpre, fpost = hand.fingers.split_transforms()
    mount = np.asarray(hand.mount, np.float64)
    wbase = np.asarray(hand.wrist.base, np.float64)
    wtool = np.asarray(hand.wrist.tool, np.float64)
    fbase = np.asarray(hand.fingers.base, np.float64)
    ftool = np.asarray(hand.fingers.tool, np.float64)
    out = [dict(name=f"{P}base", parent=None, T=mount, joint=None, axis=None, range=None, q_index=None)]
    out.append(dict(name=f"{P}wrist_link", parent=f"{P}base", T=wbase @ wpre[0], joint=f"{P}wrist",
                    axis=(0.0, 0.0, 1.0), range=(lo[0], hi[0]), q_index=0))
    out.append(dict(name=f"{P}palm", parent=f"{P}wrist_link", T=wpost[0] @ wtool, joint=None, axis=None,
                    range=None, q_index=None))
    for f, fname in enumerate(FINGER_NAMES):
        parent, prev = f"{P}palm", fbase[f]
        for k, kname in enumerate(KNUCKLE_NAMES):
            qi = 1 + 4 * f + k
            link = f"{P}{fname}_link{k}"
            out.append(dict(name=link, parent=parent, T=prev @ fpre[f, k], joint=f"{P}{fname}_{kname}",
                            axis=(0.0, 0.0, 1.0), range=(lo[qi], hi[qi]), q_index=qi))
            parent, prev = link, fpost[f, k]
        out.append(dict(name=f"{P}{fname}_tip", parent=parent, T=prev @ ftool[f], joint=None, axis=None,
                        range=None, q_index=None))
    return out


# -- Pallas (Triton) FK kernel --------------------------------------------------------------------------------
# Why a kernel: the [..., 21, 4, 4] output is 1344 bytes per hand while the input is 84, so FK is bound by writing
# frames. XLA's fusions either re-evaluate the sin/cos chain inside every output entry (``unrolled``) or
# materialize every link level (``staged``); one GPU thread per hand that keeps the frames in registers and
# writes each one once does neither.
# Hands per program (a power of 2: Triton tensors are) and warps: at batch 1M on H100s, 32 hands / 1 warp was the
# fastest or tied in all three samples of two machines (1.00e9, 1.19e9, 1.18e9 hands/s; 128 / 4: 7.2e8, 1.16e9,
# 1.15e9), and tied at 4M (1.36e9 / 1.30e9 vs 1.35e9 / 1.37e9); 256 / 4 and 128 / 2 ran ~7e8
# (experiments/results/hand/bench_kinematics_h100_s5.json, fk_variants_h100_s6.log): fewer hands per program means
# fewer registers per thread and more programs in flight. Hence the defaults of ``_fk_frames_pallas``'s ``block``
# and ``num_warps`` (arguments, so that a benchmark sweeps them without patching the module).
_P_WRIST, _P_TOOLBASE, _P_LINKS, _P_SIZE = 12, 17, 77, 177   # layout of the kernel's parameter vector


def _pallas_params(hand) -> jax.Array:
    """``[177]`` float32: ``mount @ wrist.base`` (12 entries, 3x4 row-major), the wrist's D-H row
    ``(d, a, cos alpha, sin alpha, offset)``, ``wrist.tool @ fingers.base[f]`` (5 x 12), the fingers' D-H rows
    (5 x 4 x 5, same order as the wrist's)."""
    W, F = hand.wrist, hand.fingers
    wm = jnp.stack(_compose(_entries_from_matrix(hand.mount), _entries_from_matrix(W.base)))
    wl = jnp.stack([W.d[0], W.a[0], jnp.cos(W.alpha[0]), jnp.sin(W.alpha[0]), W.offset[0]])
    tb = jnp.stack(_compose(_entries_from_matrix(W.tool[None]), _entries_from_matrix(F.base)), -1)   # [5, 12]
    fl = jnp.stack([F.d, F.a, jnp.cos(F.alpha), jnp.sin(F.alpha), F.offset], -1)                      # [5, 4, 5]
    p = jnp.concatenate([wm, wl, tb.reshape(-1), fl.reshape(-1)]).astype(jnp.float32)
    assert p.shape == (_P_SIZE,)
    return p


def _fk_kernel(p_ref, q_ref, o_ref, *, n, block, convention):
    """One program: hands ``[start, start + block)`` of ``q_ref [n, 21]`` -> ``o_ref [n, 21, 16]``.

    The last program's window is shifted back to end at ``n`` (``start = min(i * block, n - block)``): it
    recomputes a few hands of its neighbour and writes the same values again, so no masks are needed and every
    load and store stays in bounds.
    """
    from jax.experimental import pallas as pl
    start = jnp.minimum(pl.program_id(0) * block, n - block)
    rows = pl.ds(start, block)
    p = lambda k: p_ref[k]
    zero = jnp.zeros((block,), jnp.float32)
    one = jnp.ones((block,), jnp.float32)

    def link(j, at):
        t = q_ref[rows, j] + p(at + 4)
        return _link_entries_cs(jnp.cos(t), jnp.sin(t), p(at), p(at + 1), p(at + 2), p(at + 3), convention)

    def store(j, E):
        es = [jnp.broadcast_to(e, (block,)) for e in E] + [zero, zero, zero, one]
        # [block, 16] row-major 4x4 from 16 vectors by a tree of two-way stacks along the last axis (the
        # only stack Triton lowers): pairing k with k + h puts the first pairing's bit most significant.
        while len(es) > 1:
            h = len(es) // 2
            es = [jnp.stack([es[k], es[k + h]], axis=-1) for k in range(h)]
        o_ref[rows, j, :] = es[0].reshape(block, 16)

    f0 = _compose(tuple(p(i) for i in range(12)), link(0, _P_WRIST))
    store(0, f0)
    for f in range(5):
        cur = _compose(f0, tuple(p(_P_TOOLBASE + 12 * f + i) for i in range(12)))
        for k in range(4):
            cur = _compose(cur, link(1 + 4 * f + k, _P_LINKS + 20 * f + 5 * k))
            store(1 + 4 * f + k, cur)


def _fk_frames_pallas(hand, q, *, interpret: bool = False, block: int = 32, num_warps: int = 1):
    """``[..., 21, 4, 4]`` frames by the Pallas kernel (float32, revolute joints; see ``HandModel.fk``)."""
    from jax.experimental import pallas as pl
    lead = q.shape[:-1]
    n = math.prod(lead)
    if n == 0:
        return jnp.zeros(lead + (21, 4, 4), jnp.float32)
    block = min(int(block), 1 << (n.bit_length() - 1))    # a power of 2 no larger than n
    kw = {}
    if not interpret:
        from jax.experimental.pallas import triton as plgpu
        kw["compiler_params"] = plgpu.CompilerParams(num_warps=int(num_warps), num_stages=1)
    out = pl.pallas_call(
        functools.partial(_fk_kernel, n=n, block=block, convention=hand.fingers.convention),
        out_shape=jax.ShapeDtypeStruct((n, 21, 16), jnp.float32), grid=(pl.cdiv(n, block),),
        interpret=interpret, name="jaxhand_fk_frames", **kw,
    )(_pallas_params(hand), q.reshape(n, 21))
    return out.reshape(lead + (21, 4, 4))


def _pallas_frames(hand, q, auto: bool):
    """Frames by the kernel on CUDA; elsewhere in interpret mode, or ``staged`` if ``auto``. Its JVP is
    ``staged``'s; under ``vmap`` the batch axis becomes one more leading axis of the same kernel."""
    return _pallas_frames_fn(bool(auto))(hand, q)


@functools.lru_cache(maxsize=None)
def _pallas_frames_fn(auto: bool):
    def platform(hand, q):
        cuda = lambda h, x: _fk_frames_pallas(h, x)
        if auto:
            other = lambda h, x: h._fk_staged(x).frames
        else:
            other = lambda h, x: _fk_frames_pallas(h, x, interpret=True)
        return jax.lax.platform_dependent(hand, q, cuda=cuda, default=other)

    @jax.custom_batching.custom_vmap
    def batchable(hand, q):
        return platform(hand, q)

    @batchable.def_vmap
    def _vmap_rule(axis_size, in_batched, hand, q):
        hand_b, q_b = in_batched
        if any(jax.tree.leaves(hand_b)):      # vmap over hand parameters (rare): the staged path
            q = q if q_b else jnp.broadcast_to(q, (axis_size,) + q.shape)
            return jax.vmap(lambda h, x: h._fk_staged(x).frames, in_axes=(hand_b, 0))(hand, q), True
        return platform(hand, q), bool(q_b)

    @jax.custom_jvp
    def frames(hand, q):
        return batchable(hand, q)

    @frames.defjvp
    def _jvp(primals, tangents):
        _, dout = jax.jvp(lambda h, x: h._fk_staged(x).frames, primals, tangents)
        return frames(*primals), dout

    return frames


def paper_hand(side: str = "right", hand_length: float = HAND_LENGTH, dtype=None) -> HandModel:
    """The seed paper's 21-DOF hand (module docstring: layout, limits, anthropometry, the 21st joint / 22nd gear).

    Args:
      side: ``"right"`` or ``"left"`` (mirror image through the base x-z plane).
      hand_length: metres (wrist crease to middle fingertip); segment lengths scale with it.
      dtype: float dtype of the parameters (default float32, float64 under ``jax_enable_x64``).
    Returns:
      ``HandModel`` with identity ``mount``.
    Raises:
      ValueError: bad side or non-positive hand length.
    """
    if side not in ("right", "left"):
        raise ValueError(f"side must be 'right' or 'left', got {side!r}")
    if not (hand_length > 0 and math.isfinite(hand_length)):
        raise ValueError(f"hand_length must be a positive number of metres, got {hand_length!r}")
    wrist, fingers = _right_hand_tables(hand_length)
    if side == "left":
        wrist, fingers = _mirror_tables(wrist, fingers)
    return HandModel(DHChain(convention="standard", dtype=dtype, **wrist),
                     DHChain(convention="standard", dtype=dtype, **fingers), side=side, hand_length=hand_length)


_fk_jit = jax.jit(lambda hand, q, method: hand._fk(q, method), static_argnums=2)


@jax.tree_util.register_pytree_node_class
class TwoHandRig:
    """Both hands in one rig frame (x forward, y left, z up).

    ``rig.right`` / ``rig.left`` are ``HandModel``s whose ``mount`` places their base frames; ``rig.fk(q)`` takes
    ``q [..., 2, 21]`` (index 0 right, 1 left) and returns an ``FKResult`` with an extra hand axis
    (``frames [..., 2, 21, 4, 4]``, ``fingertips [..., 2, 5, 3]``) in the rig frame.
    """

    def __init__(self, right: HandModel, left: HandModel):
        if right.side != "right" or left.side != "left":
            raise ValueError("TwoHandRig needs a right and a left HandModel")
        self.right, self.left = right, left

    def tree_flatten(self):
        return (self.right, self.left), None

    @classmethod
    def tree_unflatten(cls, aux, leaves):
        obj = object.__new__(cls)
        obj.right, obj.left = leaves
        return obj

    @property
    def hands(self) -> tuple:
        return (self.right, self.left)

    def fk(self, q) -> FKResult:
        """``q [..., 2, 21]`` -> ``FKResult`` with a hand axis before the per-hand shapes (rig frame).

        Raises:
          ValueError: ``q`` is not ``[..., 2, 21]``.
        """
        q = jnp.asarray(q)
        if q.ndim < 2 or q.shape[-2:] != (2, 21):
            raise ValueError(f"rig q must have shape [..., 2, 21], got {tuple(q.shape)}")
        r, l = self.right.fk(q[..., 0, :]), self.left.fk(q[..., 1, :])
        return jax.tree.map(lambda x, y: jnp.stack([x, y], axis=q.ndim - 2), r, l)


def two_hand_rig(separation: float = 0.30, height: float = 0.0, palms: str = "inward", dtype=None) -> TwoHandRig:
    """Right and left paper hands with their base frames in one rig frame (x forward, y left, z up).

    The wrists sit at ``(0, -separation/2, height)`` (right) and ``(0, +separation/2, height)`` (left), fingers
    pointing forward (+x). ``palms="inward"``: palms face each other, thumbs up; ``palms="down"``: palms face -z.

    Raises:
      ValueError: negative separation or unknown ``palms``.
    """
    if not separation >= 0:
        raise ValueError(f"separation must be >= 0 metres, got {separation!r}")
    mounts = {}
    for side, sy in (("right", -1.0), ("left", 1.0)):
        if palms == "inward":
            z = np.array([0.0, -sy, 0.0])        # volar toward the other hand
        elif palms == "down":
            z = np.array([0.0, 0.0, -1.0])
        else:
            raise ValueError(f"palms must be 'inward' or 'down', got {palms!r}")
        x = np.array([1.0, 0.0, 0.0])
        R = np.stack([x, np.cross(z, x), z], axis=1)
        mounts[side] = _frame(R, [0.0, sy * separation / 2, height])
    return TwoHandRig(paper_hand("right", dtype=dtype).replace(mount=jnp.asarray(mounts["right"],
                                                                                  dtype or jnp.float32)),
                      paper_hand("left", dtype=dtype).replace(mount=jnp.asarray(mounts["left"],
                                                                                 dtype or jnp.float32)))
