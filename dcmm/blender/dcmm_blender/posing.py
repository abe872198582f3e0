"""Poses between Blender's armature and the model's BVH skeleton (mathutils only).

An armature made by Blender's BVH importer has one bone per BVH joint, its rest pose the BVH's
zero-channel pose, and the axis change on the object (armature space = BVH space x import scale,
Y up). So for a pose bone with rest matrix ``A_j`` (``bone.matrix_local``) and pose matrix
``P_j`` (``pose_bone.matrix``), both in armature space:

    D_j = rot(P_j) rot(A_j)^-1        the joint's world rotation (BVH: the product of local rotations)
    q_j = D_parent^-1 D_j             its BVH local rotation
    p_root = head(P_root) / scale     the root's world position in the BVH's units (cm)

and back, for a pose given as BVH local rotations and translations: forward kinematics gives D_j
and the heads, ``P_j = T(scale * head_j) D_j rot(A_j)`` and the bone's own (basis) matrix is
``(P_parent A_parent^-1 A_j)^-1 P_j`` (``A_j^-1 P_j`` for a bone without a parent).
"""
from __future__ import annotations

import statistics

from mathutils import Matrix, Quaternion, Vector

AXES = {"X": Vector((1.0, 0.0, 0.0)), "Y": Vector((0.0, 1.0, 0.0)), "Z": Vector((0.0, 0.0, 1.0))}


class BVHFormatError(Exception):
    pass


def parse_bvh(text: str) -> tuple[list[str], list[int], list[tuple], list[list[str]], float, list[list[float]]]:
    """(names, parents, offsets, channels, frame time, frames of channel values) of a BVH text."""
    names, parents, offsets, channels = [], [], [], []
    stack, opening = [], -1  # stack: the joint owning each open block (-1: an End Site)
    tokens = text.split()
    i = 0
    while i < len(tokens) and tokens[i] != "MOTION":
        t = tokens[i]
        if t in ("ROOT", "JOINT"):
            names.append(tokens[i + 1]); parents.append(stack[-1] if stack else -1)
            offsets.append((0.0, 0.0, 0.0)); channels.append([])
            opening, i = len(names) - 1, i + 2
        elif t == "End":
            opening, i = -1, i + 2
        elif t == "{":
            stack.append(opening); i += 1
        elif t == "}":
            stack.pop(); i += 1
        elif t == "OFFSET":
            if stack[-1] >= 0:
                offsets[stack[-1]] = tuple(float(v) for v in tokens[i + 1:i + 4])
            i += 4
        elif t == "CHANNELS":
            n = int(tokens[i + 1]); channels[stack[-1]] = tokens[i + 2:i + 2 + n]; i += 2 + n
        else:
            i += 1
    try:
        m = tokens.index("MOTION")
        n_frames, frame_time = int(tokens[m + 2]), float(tokens[m + 5])
    except (ValueError, IndexError):
        raise BVHFormatError("the server's BVH has no MOTION section") from None
    width = sum(len(c) for c in channels)
    values = [float(v) for v in tokens[m + 6:m + 6 + n_frames * width]]
    if len(values) != n_frames * width:
        raise BVHFormatError(f"the server's BVH has {len(values)} values for {n_frames} frames of {width}")
    return names, parents, offsets, channels, frame_time, [values[f * width:(f + 1) * width] for f in range(n_frames)]


def local_pose(offsets, channels, row: list[float]) -> tuple[list[Quaternion], list[Vector]]:
    """Local rotations and translations of one frame of channel values (intrinsic Euler, channel order)."""
    rots, locs, k = [], [], 0
    for off, chans in zip(offsets, channels):
        q, loc = Quaternion(), Vector(off)
        for c in chans:
            v = row[k]; k += 1
            if c.endswith("rotation"):
                q = q @ Quaternion(AXES[c[0]], v * 3.141592653589793 / 180.0)
            else:
                loc["XYZ".index(c[0])] = v
        rots.append(q); locs.append(loc)
    return rots, locs


def forward(parents, rots, locs) -> tuple[list[Quaternion], list[Vector]]:
    """World rotations and positions (parents come before their children in BVH order)."""
    grot, gpos = [], []
    for j, p in enumerate(parents):
        if p < 0:
            grot.append(rots[j].copy()); gpos.append(locs[j].copy())
        else:
            grot.append(grot[p] @ rots[j]); gpos.append(gpos[p] + grot[p] @ locs[j])
    return grot, gpos


def import_scale(arm, names, parents, offsets) -> float:
    """Armature units per BVH unit: the median over bones of rest bone length / model offset length."""
    ratios = []
    for j, p in enumerate(parents):
        length = Vector(offsets[j]).length
        if p < 0 or length < 1.0:
            continue
        a, b = arm.data.bones[names[j]].head_local, arm.data.bones[names[p]].head_local
        ratios.append((a - b).length / length)
    return statistics.median(ratios) if ratios else 1.0


def read_pose(arm, names, parents, root: str, scale: float) -> tuple[dict, list[float]]:
    """The armature's evaluated pose as BVH local quaternions ``{name: [x, y, z, w]}`` and the root's
    world position in BVH units."""
    world = {}
    for n in names:
        pb = arm.pose.bones[n]
        world[n] = (pb.matrix.to_3x3() @ pb.bone.matrix_local.to_3x3().inverted()).to_quaternion().normalized()
    out = {}
    for n, p in zip(names, parents):
        q = world[n] if p < 0 else world[names[p]].inverted() @ world[n]
        out[n] = [q.x, q.y, q.z, q.w]
    head = arm.pose.bones[root].head / scale
    return out, [head.x, head.y, head.z]


def basis_matrices(arm, names, parents, grot, gpos, scale: float) -> dict[str, Matrix]:
    """Each bone's basis (local) matrix that puts it at world rotation ``grot`` and head ``gpos``."""
    pose, out = {}, {}
    for n, q, p in zip(names, grot, gpos):
        bone = arm.data.bones[n]
        rest = bone.matrix_local
        pose[n] = Matrix.Translation(p * scale) @ (q.to_matrix() @ rest.to_3x3()).to_4x4()
        if bone.parent is None:
            out[n] = rest.inverted() @ pose[n]
        else:
            par = bone.parent
            out[n] = (pose[par.name] @ par.matrix_local.inverted() @ rest).inverted() @ pose[n]
    return out
