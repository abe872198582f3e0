"""Differentiable decoding of normalised pose vectors to world joint positions (PyTorch).

The same mapping as :func:`dcmm.features.decode_normalised` followed by forward kinematics, written
with rotation matrices so that joint-position keys can be searched with CMA-ES batches and refined by
gradient through the generator. Positions are in the clip's own frame: the root starts at (0, 0)
horizontally with heading 0, as :func:`dcmm.features.decode_normalised` does by default.
:func:`integrate_root` and :func:`rot6d_matrix` are twins of the numpy functions of the same names
in :mod:`dcmm.features` (tests/test_features.py checks they agree in float64).
"""
from __future__ import annotations

import numpy as np
import torch

from dcmm.features import FeatureSpec
from dcmm.io.bvh import Motion
from dcmm.kinematics import motion_to_local
from scipy.spatial.transform import Rotation


def _axis_matrix(axis: str, angle: torch.Tensor) -> torch.Tensor:
    """[..., 3, 3] rotation matrices about X, Y or Z."""
    c, s = torch.cos(angle), torch.sin(angle)
    o, z = torch.ones_like(angle), torch.zeros_like(angle)
    rows = {"X": [o, z, z, z, c, -s, z, s, c], "Y": [c, z, s, z, o, z, -s, z, c], "Z": [c, -s, z, s, c, z, z, z, o]}[axis]
    return torch.stack(rows, dim=-1).reshape(angle.shape + (3, 3))


def euler_matrix(order: str, angles: torch.Tensor) -> torch.Tensor:
    """Intrinsic Euler angles ``[..., 3]`` (radians) in ``order`` -> ``[..., 3, 3]`` (R = R_a R_b R_c)."""
    m = _axis_matrix(order[0], angles[..., 0])
    for k in (1, 2):
        m = m @ _axis_matrix(order[k], angles[..., k])
    return m


def integrate_root(root: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
    """Heading (B, T) and world root position (B, T, 3) from named root channels (B, T) each
    (:meth:`FeatureSpec.root_values`), from (0, 0) with heading 0:
    yaw_{t+1} = yaw_t + rate_t ; p_{t+1} = p_t + R_y(yaw_t) v_t (:func:`dcmm.features.integrate_root`)."""
    rate = root["yaw_rate"]
    yaw = torch.cumsum(rate, dim=1) - rate  # (B, T) exclusive cumsum, start 0
    vx, vz = root["vel_x"], root["vel_z"]
    dx = torch.cos(yaw) * vx + torch.sin(yaw) * vz
    dz = -torch.sin(yaw) * vx + torch.cos(yaw) * vz
    px, pz = torch.cumsum(dx, 1) - dx, torch.cumsum(dz, 1) - dz
    return yaw, torch.stack([px, root["height"], pz], dim=-1)  # (B, T), (B, T, 3)


def rot6d_matrix(r6: torch.Tensor) -> torch.Tensor:
    """Gram-Schmidt on the two stored columns (Zhou et al. 2019), ``[..., 6] -> [..., 3, 3]``."""
    a, b = r6[..., :3], r6[..., 3:]  # columns 0 and 1
    xa = a / a.norm(dim=-1, keepdim=True)
    yb = b - (xa * b).sum(-1, keepdim=True) * xa
    yb = yb / yb.norm(dim=-1, keepdim=True)
    return torch.stack([xa, yb, torch.cross(xa, yb, dim=-1)], dim=-1)  # [..., 3, 3], columns


class PositionDecoder(torch.nn.Module):
    """x (B, T, D) normalised -> (B, T, J, 3) world joint positions (joints under the root)."""

    def __init__(self, spec: FeatureSpec):
        super().__init__()
        self.spec = spec
        f = lambda a: torch.tensor(np.asarray(a), dtype=torch.float32)  # noqa: E731
        self.register_buffer("lo", f(spec.lo))
        self.register_buffer("hi", f(spec.hi))
        self.register_buffer("fill", f(spec.fill))
        self.register_buffer("keep", torch.tensor(spec.keep))
        self.register_buffer("root_ref", f(Rotation.from_quat(spec.root_ref).as_matrix()))
        lrot, lpos = motion_to_local(Motion(spec.skeleton, 1.0, spec.reference_values[None]))
        self.register_buffer("static_rot", f(Rotation.from_quat(lrot[0]).as_matrix()))  # (J, 3, 3)
        self.register_buffer("static_pos", f(lpos[0]))  # (J, 3)

    def forward(self, x: torch.Tensor, frames: list[int] | None = None,
                joints: list[int] | None = None) -> torch.Tensor:
        """(B, T, J, 3); with ``frames`` and/or ``joints`` only those (B, len(frames), len(joints), 3):
        the root path is integrated over the whole clip, the joint chains only where asked (the
        joint-position keys of a search need a few frames and joints, not all)."""
        spec = self.spec
        B, T, _ = x.shape
        raw = self.fill.expand(B, T, -1).clone()
        raw[..., self.keep] = (x + 1) * 0.5 * (self.hi - self.lo) + self.lo  # (B, T, D_all)
        root = spec.root_values(raw)  # channel name -> (B, T)
        yaw, root_pos = integrate_root(root)  # (B, T), (B, T, 3)
        tilt = torch.stack([yaw, root["tilt_x"], root["tilt_z"]], dim=-1)
        if frames is not None:
            root_pos, tilt, raw = root_pos[:, frames], tilt[:, frames], raw[:, frames]
        root_rot = euler_matrix("YXZ", tilt) @ self.root_ref  # (B, T', 3, 3) world rotation of the root
        seg = spec.joint_values(raw)  # (B, T', J', 3 or 6)
        J = spec.skeleton.num_joints
        parents = spec.skeleton.parents
        needed = set(range(J)) if joints is None else self._ancestors(joints)
        grot: list = [None] * J
        gpos: list = [None] * J
        grot[spec.root], gpos[spec.root] = root_rot, root_pos
        local = self._local_rotations(seg, [k for k, j in enumerate(spec.joints) if j in needed])
        for j in range(J):  # parents come before children
            p = int(parents[j])
            if j == spec.root or p < 0 or grot[p] is None or j not in needed:
                continue
            lr = local.get(j, self.static_rot[j])
            gpos[j] = gpos[p] + (grot[p] @ self.static_pos[j].unsqueeze(-1)).squeeze(-1)
            grot[j] = grot[p] @ lr
        zero = torch.zeros_like(root_pos)
        out = range(J) if joints is None else joints
        return torch.stack([gpos[j] if gpos[j] is not None else zero for j in out], dim=2)  # (B, T', J', 3)

    def _ancestors(self, joints: list[int]) -> set[int]:
        """The joints and every joint on their chains up to the root."""
        parents, out = self.spec.skeleton.parents, set()
        for j in joints:
            while j >= 0 and j not in out:
                out.add(int(j))
                j = int(parents[j])
        return out

    def _local_rotations(self, seg: torch.Tensor, columns: list[int]) -> dict[int, torch.Tensor]:
        """Joint index -> (B, T, 3, 3) local rotation, for the rotation columns asked. Computed for
        all of them at once (6D) or per Euler order (a handful of orders for the whole skeleton):
        per-joint small tensor ops cost more than the arithmetic."""
        joints = self.spec.joints
        if self.spec.rotation == "6d":
            m = rot6d_matrix(seg[..., columns, :])  # (B, T, C, 3, 3)
            return {joints[k]: m[..., i, :, :] for i, k in enumerate(columns)}
        out = {}
        for order in dict.fromkeys(self.spec.orders[k] for k in columns):
            group = [k for k in columns if self.spec.orders[k] == order]
            m = euler_matrix(order, seg[..., group, :])  # (B, T, G, 3, 3)
            out.update({joints[k]: m[..., i, :, :] for i, k in enumerate(group)})
        return out
