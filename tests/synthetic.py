"""Synthetic BVH text for tests: any joint count, channel layout, Euler order and End Sites.

Everything is driven by a seeded numpy generator, so a call with the same arguments always
returns the same text. Motion is smooth (a few low-frequency sinusoids per channel) and the
moving root walks forward while turning, like a captured clip.

Joints are numbered in file (depth-first) order; ``parents[j] < j`` and every parent is an
ancestor-or-self of joint ``j - 1`` (that is what depth-first order means), so the joint order of
the text is exactly the order a reader returns.
"""
from __future__ import annotations

from collections.abc import Sequence

import numpy as np

POSITION_CHANNELS = ("Xposition", "Yposition", "Zposition")


def random_parents(num_joints: int, rng: np.random.Generator) -> list[int]:
    """A random tree in depth-first order: joint j hangs below joint j - 1 or one of its ancestors."""
    parents = [-1]
    for j in range(1, num_joints):
        chain = [j - 1]
        while parents[chain[-1]] >= 0:
            chain.append(parents[chain[-1]])
        # favour deep chains (limbs) but branch now and then
        parents.append(chain[0] if rng.random() < 0.6 else int(rng.choice(chain)))
    return parents


def _check_dfs(parents: Sequence[int]) -> None:
    for j, p in enumerate(parents):
        if j == 0:
            if p != -1:
                raise ValueError("joint 0 must be a root")
            continue
        chain, a = set(), j - 1
        while a >= 0:
            chain.add(a)
            a = parents[a]
        if p != -1 and p not in chain:
            raise ValueError(f"parents {list(parents)} are not in depth-first order (joint {j})")


def _per_joint(value, n: int, what: str) -> list:
    if isinstance(value, (str, int)) or value is None:
        return [value] * n
    value = list(value)
    if len(value) != n:
        raise ValueError(f"{what}: expected {n} entries, got {len(value)}")
    return value


def _smooth(rng: np.random.Generator, t: np.ndarray, amplitude: float, terms: int = 3) -> np.ndarray:
    """A smooth random signal: a constant plus a few sinusoids below 1.2 Hz."""
    out = np.full_like(t, rng.uniform(-0.5, 0.5) * amplitude)
    for _ in range(terms):
        f = rng.uniform(0.2, 1.2)
        out += rng.uniform(0.2, 0.5) * amplitude * np.sin(2 * np.pi * f * t + rng.uniform(0, 2 * np.pi))
    return out


def make_skeleton(num_joints: int = 6, *, channels=3, root_channels: int = 6, orders="ZXY",
                  parents: Sequence[int] | None = None, end_sites: Sequence[int] | None = None,
                  names: Sequence[str] | None = None, static_root: bool = False, seed: int = 0) -> dict:
    """The hierarchy as plain lists (names, parents, offsets, channels, end_sites, orders).

    ``channels``: 3 (rotation only) or 6 (positions then rotations) for non-root joints, one
    value or one per joint. ``root_channels``: 6 or 3 for roots. ``orders``: an intrinsic Euler
    order such as "ZXY" (channels "Zrotation Xrotation Yrotation"), one or one per joint.
    ``end_sites``: joints carrying an End Site (default: every leaf). ``static_root``: joint 0 is
    a static 6-channel root (values all zero, like ``joint_Root`` in the shared data) and the
    moving root is joint 1.
    """
    rng = np.random.default_rng(seed)
    if parents is None:
        if static_root:
            parents = [-1] + [p + 1 for p in random_parents(num_joints - 1, rng)]
            parents[1] = 0
        else:
            parents = random_parents(num_joints, rng)
    parents = [int(p) for p in parents]
    if len(parents) != num_joints:
        raise ValueError(f"parents has {len(parents)} entries for {num_joints} joints")
    _check_dfs(parents)
    orders = _per_joint(orders, num_joints, "orders")
    counts = _per_joint(channels, num_joints, "channels")
    for j, p in enumerate(parents):
        if p < 0 or (static_root and j == 1):
            counts[j] = root_channels
    chans = []
    for j in range(num_joints):
        rot = tuple(f"{a}rotation" for a in orders[j])
        if sorted(orders[j]) != ["X", "Y", "Z"]:
            raise ValueError(f"bad Euler order {orders[j]!r}")
        if counts[j] == 6:
            chans.append(POSITION_CHANNELS + rot)
        elif counts[j] == 3:
            chans.append(rot)
        else:
            raise ValueError(f"channel count must be 3 or 6, not {counts[j]}")
    offsets = rng.uniform(-1.0, 1.0, (num_joints, 3)) * 4.0
    offsets[:, 1] += 12.0  # bones mostly point up; any direction works
    offsets[[j for j, p in enumerate(parents) if p < 0]] = 0.0
    leaves = [j for j in range(num_joints) if j not in parents]
    sites = {j: rng.uniform(-1.0, 1.0, 3) * 3.0 + np.array([0.0, 5.0, 0.0])
             for j in (leaves if end_sites is None else end_sites)}
    if names is None:
        names = (["joint_Root"] if static_root else []) + [f"J{j}" for j in range(num_joints)]
        names = names[:num_joints]
    return {"names": list(names), "parents": parents, "offsets": offsets, "channels": chans,
            "end_sites": [sites.get(j) for j in range(num_joints)], "orders": orders,
            "static_root": static_root}


def make_values(skel: dict, frames: int = 20, frame_time: float = 1 / 30, *, amplitude: float = 35.0,
                speed: float = 40.0, turn_rate: float = 0.6, hinge: dict | None = None,
                heading: float = 0.0, seed: int = 0) -> np.ndarray:
    """(frames, C) smooth channel values for ``skel`` (degrees, file units).

    The moving root walks at ``speed`` units/s along its heading, which turns at up to
    ``turn_rate`` rad/s; its height bobs and it tilts a little. Other joints rotate smoothly by
    about ``amplitude`` degrees; position channels of non-root joints hold the bone offset.
    ``hinge``: {joint: "X"}: that joint rotates about one axis only (the others stay 0).
    """
    rng = np.random.default_rng(seed + 1000)
    hinge = hinge or {}
    t = np.arange(frames) * frame_time
    moving_root = 1 if skel["static_root"] else 0
    cols = []
    for j, chans in enumerate(skel["channels"]):
        static = skel["static_root"] and j == 0
        is_root = skel["parents"][j] < 0 or j == moving_root
        yaw = heading + np.cumsum(np.full(frames, frame_time) * turn_rate * np.sin(0.7 * t + rng.uniform(0, 6)))
        for c in chans:
            axis = c[0]
            if static:
                v = np.zeros(frames)
            elif c.endswith("position"):
                if is_root:
                    if axis == "Y":
                        v = 90.0 + 3.0 * np.sin(2 * np.pi * 1.5 * t + rng.uniform(0, 6))
                    else:
                        step = speed * frame_time
                        dx, dz = step * np.sin(yaw), step * np.cos(yaw)
                        v = np.concatenate([[0.0], np.cumsum((dx if axis == "X" else dz)[:-1])])[:frames]
                        v += rng.uniform(-50, 50)
                else:
                    v = np.full(frames, skel["offsets"][j]["XYZ".index(axis)])
            elif is_root and axis == "Y":
                v = np.degrees(yaw)
            elif is_root:
                v = _smooth(rng, t, 6.0)
            elif j in hinge and axis != hinge[j]:
                v = np.zeros(frames)
            else:
                v = _smooth(rng, t, amplitude)
            cols.append(v)
    return np.stack(cols, axis=1) if cols else np.zeros((frames, 0))


def format_text(skel: dict, values: np.ndarray, frame_time: float = 1 / 30, indent: str = "\t",
                site_first: bool = False) -> str:
    """BVH text for a skeleton dict and values. ``site_first``: End Sites of inner joints come
    before their children (legal, unusual) instead of after."""
    parents = skel["parents"]
    children: list[list[int]] = [[] for _ in parents]
    for c, p in enumerate(parents):
        if p >= 0:
            children[p].append(c)
    out = ["HIERARCHY"]

    def site(j: int, pad: str) -> None:
        e = skel["end_sites"][j]
        out.extend([f"{pad}{indent}End Site", f"{pad}{indent}{{",
                    f"{pad}{indent}{indent}OFFSET {e[0]:.6f} {e[1]:.6f} {e[2]:.6f}", f"{pad}{indent}}}"])

    # depth-first with an explicit stack (a 1024-joint chain must not hit the recursion limit)
    stack = [(j, 0, False) for j in reversed(range(len(parents))) if parents[j] < 0]
    while stack:
        j, depth, closing = stack.pop()
        pad = indent * depth
        has_site = skel["end_sites"][j] is not None
        if closing:
            if has_site and not site_first:
                site(j, pad)
            out.append(f"{pad}}}")
            continue
        o = skel["offsets"][j]
        out.append(f"{pad}{'ROOT' if parents[j] < 0 else 'JOINT'} {skel['names'][j]}")
        out.append(f"{pad}{{")
        out.append(f"{pad}{indent}OFFSET {o[0]:.6f} {o[1]:.6f} {o[2]:.6f}")
        out.append(f"{pad}{indent}CHANNELS {len(skel['channels'][j])} {' '.join(skel['channels'][j])} ")
        if has_site and site_first:
            site(j, pad)
        stack.append((j, depth, True))
        stack.extend((c, depth + 1, False) for c in reversed(children[j]))

    out += ["MOTION", f"Frames:\t{len(values)}", f"Frame Time:\t{frame_time:.7f}"]
    out += [" ".join(f"{v:.6f}" for v in row) for row in values]
    return "\n".join(out) + "\n"


def make_bvh_text(num_joints: int = 6, *, frames: int = 20, frame_time: float = 1 / 30, channels=3,
                  root_channels: int = 6, orders="ZXY", parents: Sequence[int] | None = None,
                  end_sites: Sequence[int] | None = None, names: Sequence[str] | None = None,
                  static_root: bool = False, amplitude: float = 35.0, speed: float = 40.0,
                  turn_rate: float = 0.6, hinge: dict | None = None, heading: float = 0.0,
                  site_first: bool = False, indent: str = "\t", seed: int = 0,
                  motion_seed: int | None = None) -> str:
    """Synthetic BVH text; see :func:`make_skeleton` and :func:`make_values` for the arguments.

    ``seed`` fixes the skeleton; ``motion_seed`` (default ``seed``) fixes the motion, so several
    clips of one skeleton are ``make_bvh_text(..., seed=s, motion_seed=k)`` for k = 0, 1, ...
    """
    skel = make_skeleton(num_joints, channels=channels, root_channels=root_channels, orders=orders,
                         parents=parents, end_sites=end_sites, names=names, static_root=static_root, seed=seed)
    values = make_values(skel, frames, frame_time, amplitude=amplitude, speed=speed, turn_rate=turn_rate,
                         hinge=hinge, heading=heading, seed=seed if motion_seed is None else motion_seed)
    return format_text(skel, values, frame_time, indent=indent, site_first=site_first)


def assert_same_motion(a, b, atol: float = 1e-6) -> None:
    """Two Motions have the same hierarchy (names, parents, offsets, channels, End Sites) and
    the same frame time and values (within ``atol``, file units and degrees)."""
    sa, sb = a.skeleton, b.skeleton
    assert sa.names == sb.names
    np.testing.assert_array_equal(sa.parents, sb.parents)
    assert [tuple(c) for c in sa.channels] == [tuple(c) for c in sb.channels]
    np.testing.assert_allclose(sa.offsets, sb.offsets, rtol=1e-9, atol=atol)
    assert [e is None for e in sa.end_sites] == [e is None for e in sb.end_sites]
    for ea, eb in zip(sa.end_sites, sb.end_sites):
        if ea is not None:
            np.testing.assert_allclose(ea, eb, rtol=1e-9, atol=atol)
    assert abs(a.frame_time - b.frame_time) <= 1e-9 * a.frame_time
    assert a.values.shape == b.values.shape
    np.testing.assert_allclose(a.values, b.values, rtol=1e-9, atol=atol)
