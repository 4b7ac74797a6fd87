"""Serial-robot kinematic models: modified (Craig) and standard DH, joint couplings, presets.

Convention
----------
Joint readings ``q`` are the controller's values in **degrees**; lengths are **mm**.
``flange2base(q)`` maps flange (tool0) coordinates into the robot's base frame. The DH angle of
joint ``i`` is ``theta_i = (C @ q)_i + theta_offset_i`` where the constant coupling matrix ``C``
is the identity, or for ``abb_parallelogram`` has ``theta_3 = q3 - q2`` (ABB arms with a
parallel linkage report the upper arm's absolute angle).

- ``modified_dh`` (Craig): ``T_i = RotX(alpha_{i-1}) TransX(a_{i-1}) RotZ(theta_i) TransZ(d_i)``;
  joint ``i`` turns about the z axis of frame ``i``.
- ``standard_dh``: ``T_i = RotZ(theta_i) TransZ(d_i) TransX(a_i) RotX(alpha_i)``; joint ``i``
  turns about the z axis of frame ``i - 1``.

``flange2base = T_1 ... T_n @ tool0`` (``tool0`` defaults to the identity).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from .._io import check_known_keys, load_yaml, parse_float
from ..errors import InputError

CONVENTIONS = ("modified_dh", "standard_dh")
COUPLINGS = ("none", "abb_parallelogram")
#: The keys of a kinematic model file and of one DH row (formats.md): a misspelt ``coupling``
#: would otherwise silently drop the parallelogram coupling.
KINEMATICS_KEYS = ("name", "convention", "joints", "coupling", "tool0")
JOINT_KEYS = ("alpha", "a", "d", "theta_offset")


@dataclass(frozen=True)
class DHJoint:
    """One row of a DH table (mm, degrees).

    In ``modified_dh`` the row of joint ``i`` holds ``alpha_{i-1}``, ``a_{i-1}``, ``d_i``; in
    ``standard_dh`` it holds ``alpha_i``, ``a_i``, ``d_i``.
    """

    alpha: float
    a: float
    d: float
    theta_offset: float = 0.0


@dataclass(frozen=True, eq=False)
class KinematicModel:
    """A serial arm: DH table, convention, coupling, optional ``tool0`` (last DH frame → flange).

    Convention
    ----------
    See the module docstring: readings in degrees, lengths in mm, ``flange2base`` maps flange
    points into the base frame.
    """

    name: str
    joints: tuple[DHJoint, ...]
    convention: str = "modified_dh"
    coupling: str = "none"
    tool0: np.ndarray | None = field(default=None)

    def __post_init__(self) -> None:
        if self.convention not in CONVENTIONS:
            raise InputError(f"kinematic model '{self.name}': convention '{self.convention}' is "
                             f"unknown, expected one of {', '.join(CONVENTIONS)}.")
        if self.coupling not in COUPLINGS:
            raise InputError(f"kinematic model '{self.name}': coupling '{self.coupling}' is "
                             f"unknown, expected one of {', '.join(COUPLINGS)}.")
        if len(self.joints) < 1:
            raise InputError(f"kinematic model '{self.name}': no joints.")
        if self.coupling == "abb_parallelogram" and len(self.joints) < 3:
            raise InputError(f"kinematic model '{self.name}': coupling 'abb_parallelogram' needs "
                             f"at least 3 joints.")
        if self.tool0 is not None:
            from ..geometry.transforms import check_transform
            tool0 = check_transform(self.tool0, f"kinematic model '{self.name}' tool0")
            object.__setattr__(self, "tool0", tool0)

    # ----------------------------------------------------------------------------------------
    @property
    def n_joints(self) -> int:
        return len(self.joints)

    @property
    def coupling_matrix(self) -> np.ndarray:
        """``C`` with ``theta_dh = C @ q + theta_offset``, shape (n, n)."""
        C = np.eye(self.n_joints)
        if self.coupling == "abb_parallelogram":
            C[2, 1] = -1.0
        return C

    def _readings(self, q_deg) -> tuple[np.ndarray, bool]:
        q = np.asarray(q_deg, dtype=np.float64)
        single = q.ndim == 1
        q = np.atleast_2d(q)
        if q.ndim != 2 or q.shape[1] != self.n_joints:
            raise InputError(f"kinematic model '{self.name}': joint readings have shape "
                             f"{np.shape(q_deg)}, expected ({self.n_joints},) or "
                             f"(N, {self.n_joints}).")
        return q, single

    def dh_angles_deg(self, q_deg) -> np.ndarray:
        """DH angles ``theta`` (deg) from readings: (n,) or (N, n) in, same shape out."""
        q, single = self._readings(q_deg)
        theta = q @ self.coupling_matrix.T + np.array([j.theta_offset for j in self.joints])
        return theta[0] if single else theta

    def frames(self, q_deg) -> np.ndarray:
        """Frame ``k`` in the base for ``k = 0..n``, then the flange: shape (N, n + 2, 4, 4).

        Frame 0 is the base itself; frame ``n + 1`` is the flange (frame ``n`` @ ``tool0``).
        A single reading (n,) gives shape (n + 2, 4, 4).
        """
        q, single = self._readings(q_deg)
        theta = np.radians(q @ self.coupling_matrix.T
                           + np.array([j.theta_offset for j in self.joints]))
        N = q.shape[0]
        out = np.empty((N, self.n_joints + 2, 4, 4))
        T = np.broadcast_to(np.eye(4), (N, 4, 4)).copy()
        out[:, 0] = T
        for i, joint in enumerate(self.joints):
            T = T @ _dh_link(theta[:, i], joint, self.convention)
            out[:, i + 1] = T
        tool0 = np.eye(4) if self.tool0 is None else self.tool0
        out[:, -1] = T @ tool0
        return out[0] if single else out

    def flange2base(self, q_deg) -> np.ndarray:
        """Forward kinematics: ``flange2base`` of readings ``q_deg``.

        Parameters
        ----------
        q_deg : array_like, shape (n,) or (N, n)
            Joint readings in degrees, as the controller reports them.

        Returns
        -------
        flange2base : ndarray, shape (4, 4) or (N, 4, 4)
            Flange pose in the base frame (mm).
        """
        return self.frames(q_deg)[..., -1, :, :]

    def reading_twists(self, q_deg) -> np.ndarray:
        """Unit twists of each joint *reading* in the base frame: shape (N, n, 6) or (n, 6).

        Convention
        ----------
        Row ``j`` is ``[omega, v]`` with ``omega`` the angular velocity (rad per rad of reading
        ``j``) and ``v`` the velocity of the point at the base origin, both in the base frame:
        a base point ``p`` moving with the flange changes by ``omega × p + v`` per radian. The
        coupling is included (for ``abb_parallelogram`` the reading ``q2`` moves the forearm in
        translation only).
        """
        F = self.frames(q_deg)
        single = F.ndim == 3
        F = F[None] if single else F
        n = self.n_joints
        # DH joint i turns about z of frame i (modified) or of frame i - 1 (standard).
        idx = np.arange(1, n + 1) if self.convention == "modified_dh" else np.arange(0, n)
        joint_frames = F[:, idx]           # (N, n, 4, 4)
        axes = joint_frames[..., :3, 2]
        origins = joint_frames[..., :3, 3]
        dh_twists = np.concatenate([axes, np.cross(origins, axes)], axis=-1)  # v = o × ω
        twists = np.einsum("ij,nik->njk", self.coupling_matrix, dh_twists)
        return twists[0] if single else twists

    def point_jacobian(self, q_deg, point_flange) -> np.ndarray:
        """d(point in base)/d(readings) in mm per **degree**: shape (N, 3, n) or (3, n).

        ``point_flange`` (3,) is fixed in the flange frame (e.g. the SMR centre).
        """
        q, single = self._readings(q_deg)
        tw = self.reading_twists(q)                                     # (N, n, 6)
        p = self.flange2base(q) @ np.append(np.asarray(point_flange, float), 1.0)
        p = p[:, :3]                                                    # (N, 3)
        J = np.cross(tw[:, :, :3], p[:, None, :]) + tw[:, :, 3:]        # (N, n, 3)
        J = np.swapaxes(J, 1, 2) * (np.pi / 180.0)
        return J[0] if single else J

    def with_errors(self, dh_errors) -> "KinematicModel":
        """A copy with DH errors added: ``dh_errors`` shape (n, 4) = (dalpha deg, da mm, dd mm,
        dtheta deg) per joint row."""
        e = np.asarray(dh_errors, dtype=np.float64)
        if e.shape != (self.n_joints, 4):
            raise InputError(f"dh_errors has shape {e.shape}, expected ({self.n_joints}, 4).")
        joints = tuple(DHJoint(j.alpha + de[0], j.a + de[1], j.d + de[2], j.theta_offset + de[3])
                       for j, de in zip(self.joints, e))
        return replace(self, joints=joints, name=f"{self.name}+errors")

    def to_dict(self) -> dict:
        """The YAML mapping of formats.md."""
        return {"name": self.name, "convention": self.convention,
                "joints": [{"alpha": float(j.alpha), "a": float(j.a), "d": float(j.d),
                            "theta_offset": float(j.theta_offset)} for j in self.joints],
                "coupling": self.coupling,
                "tool0": None if self.tool0 is None else self.tool0.tolist()}


def _dh_link(theta_rad: np.ndarray, joint: DHJoint, convention: str) -> np.ndarray:
    """Batched link transform (N, 4, 4) for DH angles ``theta_rad`` (N,)."""
    ct, st = np.cos(theta_rad), np.sin(theta_rad)
    al = np.radians(joint.alpha)
    ca, sa = np.cos(al), np.sin(al)
    N = theta_rad.shape[0]
    T = np.zeros((N, 4, 4))
    T[:, 3, 3] = 1.0
    if convention == "modified_dh":
        # RotX(alpha) TransX(a) RotZ(theta) TransZ(d)
        T[:, 0, 0], T[:, 0, 1], T[:, 0, 2], T[:, 0, 3] = ct, -st, 0.0, joint.a
        T[:, 1, 0], T[:, 1, 1], T[:, 1, 2], T[:, 1, 3] = st * ca, ct * ca, -sa, -sa * joint.d
        T[:, 2, 0], T[:, 2, 1], T[:, 2, 2], T[:, 2, 3] = st * sa, ct * sa, ca, ca * joint.d
    else:
        # RotZ(theta) TransZ(d) TransX(a) RotX(alpha)
        T[:, 0, 0], T[:, 0, 1], T[:, 0, 2], T[:, 0, 3] = ct, -st * ca, st * sa, joint.a * ct
        T[:, 1, 0], T[:, 1, 1], T[:, 1, 2], T[:, 1, 3] = st, ct * ca, -ct * sa, joint.a * st
        T[:, 2, 0], T[:, 2, 1], T[:, 2, 2], T[:, 2, 3] = 0.0, sa, ca, joint.d
    return T


# --------------------------------------------------------------------------------------------
# presets and the YAML reader
def _abb_irb1400() -> KinematicModel:
    rows = [(0, 0, 475, 0), (-90, 150, 0, -90), (0, 600, 0, 0),
            (-90, 120, 720, 0), (90, 0, 0, 0), (-90, 0, 85, 180)]
    return KinematicModel("abb_irb1400", tuple(DHJoint(*map(float, r)) for r in rows),
                          "modified_dh", "abb_parallelogram", None)


#: Preset models by name (formats.md): the ABB IRB 1400 / 1410 table.
PRESETS = {"abb_irb1400": _abb_irb1400}


def kinematics_from_dict(data: dict, where: str) -> KinematicModel:
    """Build a model from the formats.md mapping; errors name ``where`` and the field."""
    check_known_keys(data, KINEMATICS_KEYS, where)
    name = str(data.get("name", Path(where).stem))
    convention = data.get("convention", "modified_dh")
    if convention not in CONVENTIONS:
        raise InputError(f"{where}: field 'convention' is '{convention}', expected one of "
                         f"{', '.join(CONVENTIONS)}.")
    coupling = data.get("coupling", "none")
    coupling = "none" if coupling in (None, False) else coupling
    if coupling not in COUPLINGS:
        raise InputError(f"{where}: field 'coupling' is '{coupling}', expected one of "
                         f"{', '.join(COUPLINGS)}.")
    rows = data.get("joints")
    if not isinstance(rows, list) or not rows:
        raise InputError(f"{where}: field 'joints' must be a non-empty list of "
                         f"{{alpha, a, d, theta_offset}} mappings.")
    joints = []
    for i, row in enumerate(rows):
        if not isinstance(row, dict):
            raise InputError(f"{where}: field 'joints[{i}]' must be a mapping with alpha, a, d, "
                             f"theta_offset.")
        check_known_keys(row, JOINT_KEYS, where, f"joints[{i}]")
        for key in ("alpha", "a", "d"):
            if key not in row:
                raise InputError(f"{where}: field 'joints[{i}].{key}' is missing.")
        joints.append(DHJoint(*(parse_float(row.get(k, 0.0), where, f"joints[{i}].{k}")
                                for k in ("alpha", "a", "d", "theta_offset"))))
    tool0 = data.get("tool0")
    if tool0 is not None:
        try:
            arr = np.asarray(tool0, dtype=np.float64)
        except (TypeError, ValueError):
            raise InputError(f"{where}: field 'tool0' must be a 4x4 matrix of numbers.") from None
        if arr.shape != (4, 4) or not np.all(np.isfinite(arr)):
            raise InputError(f"{where}: field 'tool0' has shape {arr.shape}, expected a finite "
                             f"4x4 matrix.")
        from ..geometry.transforms import check_transform
        try:
            tool0 = check_transform(arr, "tool0")
        except InputError as exc:
            raise InputError(f"{where}: field 'tool0': {exc}") from None
    return KinematicModel(name, tuple(joints), convention, coupling, tool0)


def read_kinematics(path_or_preset: str | os.PathLike | KinematicModel) -> KinematicModel:
    """A kinematic model from a preset name (``abb_irb1400``) or a YAML file (formats.md).

    A :class:`KinematicModel` passes through unchanged.
    """
    if isinstance(path_or_preset, KinematicModel):
        return path_or_preset
    key = str(path_or_preset)
    if key in PRESETS:
        return PRESETS[key]()
    p = Path(key)
    if not p.exists() and p.suffix.lower() not in (".yaml", ".yml"):
        raise InputError(f"kinematic model '{key}' is neither a preset ({', '.join(PRESETS)}) "
                         f"nor an existing YAML file.")
    data = load_yaml(p, "kinematic model")
    return kinematics_from_dict(data, f"kinematic model file '{p}'")
