"""Poses between Blender's armature and the model's BVH skeleton (mathutils only).

An armature made by Blender's BVH importer has one bone per BVH joint and its rest pose is the
BVH's zero-channel pose; armature space is the BVH's space turned to Blender's axes (Z up with the
importer's defaults) and scaled. The turn ``C`` (armature -> BVH vectors, one of the 24 axis-aligned
rotations) and the scale are measured from the rest bones against the model's offsets. For a pose
bone with rest matrix ``A_j`` (``bone.matrix_local``) and pose matrix ``P_j`` (``pose_bone.matrix``):

    D_j = C rot(P_j) rot(A_j)^-1 C^-1   the joint's world rotation (BVH: the product of local rotations)
    q_j = D_parent^-1 D_j               its BVH local rotation
    p_root = C head(P_root) / scale     the root's world position in the BVH's units (cm)

and back, for a pose given as BVH local rotations and translations: forward kinematics gives D_j
and the heads, ``P_j = T(scale C^-1 head_j) C^-1 D_j C rot(A_j)`` and the bone's own (basis) matrix
is ``(P_parent A_parent^-1 A_j)^-1 P_j`` (``A_j^-1 P_j`` for a bone without a parent).
"""
from __future__ import annotations

import itertools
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


def axis_turns() -> list[Matrix]:
    """The 24 rotations that map axes onto signed axes."""
    out = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1.0, -1.0), repeat=3):
            m = Matrix([[signs[r] if c == perm[r] else 0.0 for c in range(3)] for r in range(3)])
            if m.determinant() > 0:
                out.append(m)
    return out


def import_axes(arm, names, parents, offsets) -> Matrix:
    """``C``: the axis-aligned rotation taking armature vectors to BVH vectors that best maps the
    rest bones onto the model's offsets."""
    pairs = [(arm.data.bones[names[j]].head_local - arm.data.bones[names[p]].head_local, Vector(offsets[j]))
             for j, p in enumerate(parents) if p >= 0 and Vector(offsets[j]).length >= 1.0]

    def misfit(c: Matrix) -> float:
        return sum(((c @ a).normalized() - b.normalized()).length for a, b in pairs if a.length > 0)
    return min(axis_turns(), key=misfit)


def read_pose(arm, names, parents, root: str, scale: float, axes: Matrix) -> tuple[dict, list[float]]:
    """The armature's evaluated pose as BVH local quaternions ``{name: [x, y, z, w]}`` and the root's
    world position in BVH units."""
    world = {}
    for n in names:
        pb = arm.pose.bones[n]
        d = pb.matrix.to_3x3() @ pb.bone.matrix_local.to_3x3().inverted()
        world[n] = (axes @ d @ axes.transposed()).to_quaternion().normalized()
    out = {}
    for n, p in zip(names, parents):
        q = world[n] if p < 0 else world[names[p]].inverted() @ world[n]
        out[n] = [q.x, q.y, q.z, q.w]
    head = axes @ arm.pose.bones[root].head / scale
    return out, [head.x, head.y, head.z]


def basis_matrices(arm, names, parents, grot, gpos, scale: float, axes: Matrix) -> dict[str, Matrix]:
    """Each bone's basis (local) matrix that puts it at BVH world rotation ``grot`` and head ``gpos``."""
    pose, out, back = {}, {}, axes.transposed()
    for n, q, p in zip(names, grot, gpos):
        bone = arm.data.bones[n]
        rest = bone.matrix_local
        rot = back @ q.to_matrix() @ axes @ rest.to_3x3()
        pose[n] = Matrix.Translation(back @ (p * scale)) @ rot.to_4x4()
        if bone.parent is None:
            out[n] = rest.inverted() @ pose[n]
        else:
            par = bone.parent
            out[n] = (pose[par.name] @ par.matrix_local.inverted() @ rest).inverted() @ pose[n]
    return out
