"""Keys and timelines as users write them, checked and turned into :class:`Key` and :class:`Segment`.

    CLIP.bvh:FRAME           the pose at FRAME of a BVH clip (counted at the clip's own rate), any frame
    CLIP.bvh:FRAME@TARGET    ... that must appear at frame TARGET of the generated clip (a timed key)
    POSE.json                {"pose": [D values], "frame": F?, "joints": [...]?}: a normalised pose vector
    JOINT:FRAME:X,Y,Z        a joint-position key in cm, in the generated clip's frame (FRAME '*': any)

A timeline file (README) is ``{"mode"?, "overlap"?, "via"?, "segments": [{"latent": FILE} or
{"keys": [KEY, ...], "joints"?, "hold"?}, ...]}``; :func:`read_timeline` checks its shape with no
model at hand, :func:`load_timeline` reads its latents and keys for a model. Every error names the
file (or the key) and what to write instead.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dcmm.errors import InputError
from dcmm.features import FeatureSpec
from dcmm.io.files import read_small_text
from dcmm.search.keys import Key, Segment, key_from_motion
from dcmm.search.objective import MAX_KEYS, check_timed_keys

MODES = ("continuous", "transitions")
VIAS = ("search", "paper")


def read_json(path: str | Path, what: str):
    """A JSON file's value; InputError naming the file when it is not JSON (NaN and Infinity included)."""
    def refuse(constant: str):
        raise InputError(f"{path}: {constant} is not valid JSON")

    try:
        return json.loads(read_small_text(path, what), parse_constant=refuse)
    except json.JSONDecodeError as e:
        raise InputError(f"{path}: not a {what} JSON file ({e})") from None
    except RecursionError:
        raise InputError(f"{path}: nested too deeply to be a {what} JSON file") from None
    except UnicodeDecodeError as e:
        raise InputError(f"{path}: not a UTF-8 text file ({e.reason} at byte {e.start})") from None


def parse_key(spec: FeatureSpec, text: str, joints: list[str] | None = None) -> Key:
    """``CLIP.bvh:FRAME[@TARGET]`` or a pose JSON file (module docstring); ``joints``: a partial key."""
    from dcmm.io.bvh import read_bvh

    if text.endswith(".json"):
        return _pose_file_key(spec, text, joints)
    path, _, rest = text.rpartition(":")
    if not path:
        raise InputError(f"key {text!r}: write CLIP.bvh:FRAME or CLIP.bvh:FRAME@TARGET_FRAME, or a pose .json")
    frame, at, target = rest.partition("@")
    if at and not target:
        raise InputError(f"key {text!r}: a target frame after '@' (CLIP.bvh:FRAME@TARGET_FRAME), or no '@'")
    try:
        frame_i, target_i = int(frame), (int(target) if target else None)
    except ValueError:
        raise InputError(f"key {text!r}: FRAME and TARGET_FRAME must be integers") from None
    return key_from_motion(spec, read_bvh(path), frame_i, joints, target_i)


def _pose_file_key(spec: FeatureSpec, path: str, joints: list[str] | None) -> Key:
    d = read_json(path, "pose")
    if isinstance(d, dict):  # a misspelt "frme" would make a timed key free without a word
        _check_fields(path, d, POSE_FIELDS, "README, Key poses")
    pose = d.get("pose") if isinstance(d, dict) else None
    if not (isinstance(pose, list) and all(isinstance(v, (int, float)) and not isinstance(v, bool)
                                           and abs(v) <= MAX_POSE_VALUE for v in pose)):
        raise InputError(f"{path}: a pose JSON is an object with a 'pose' list of {spec.dim} normalised numbers "
                         f"(the model's poses lie in [-1, 1]; at most {MAX_POSE_VALUE:g} in size)")
    frame, wanted = d.get("frame"), d.get("joints") or joints
    if joints and d.get("joints") and list(d["joints"]) != list(joints):
        raise InputError(f"{path}: the file names joints {d['joints']} and the command {joints}: give them once")
    if frame is not None and (not isinstance(frame, int) or isinstance(frame, bool) or frame < 0):
        raise InputError(f"{path}: 'frame' must be a non-negative integer (the target frame), not {frame!r}")
    if not isinstance(wanted, (list, type(None))) or not all(isinstance(j, str) for j in wanted or []) or d.get("joints") == []:
        raise InputError(f"{path}: 'joints' must be a non-empty list of joint names (leave it out for every joint)")
    mask = spec.joint_mask(wanted) if wanted else None
    return Key(pose=np.asarray(pose, float), mask=mask, frame=frame, label=path,
               joints=list(wanted) if wanted else None)


def parse_position_key(text: str) -> Key:
    """``JOINT:FRAME:X,Y,Z`` (FRAME may be ``*`` for any frame), cm in the generated clip's frame."""
    try:
        joint, frame, xyz = text.split(":")
        pos = np.array([float(v) for v in xyz.split(",")])
        target = None if frame == "*" else int(frame)
    except ValueError:
        raise InputError(f"--pos {text!r}: write JOINT:FRAME:X,Y,Z, e.g. Hand_R:12:30,150,20") from None
    if pos.shape != (3,):
        raise InputError(f"--pos {text!r}: the position needs 3 values")
    if not np.all(np.isfinite(pos)) or (target is not None and target < 0):
        raise InputError(f"--pos {text!r}: X,Y,Z must be finite numbers and FRAME a non-negative integer or '*'")
    if np.abs(pos).max() > MAX_POSITION_CM:
        raise InputError(f"--pos {text!r}: X,Y,Z must be within +/-{MAX_POSITION_CM:g} cm of the clip's origin")
    return Key(pose=None, frame=target, joint=joint, position=pos, label=f"{joint}@{frame}")


def load_model_code(model, path: str | Path) -> tuple[np.ndarray, np.ndarray | None]:
    """(z, detail code or None) of a latent file, checked against ``model`` (a loaded model file)."""
    from dcmm.generate import load_code

    shape = model.generator.detail_shape
    z, detail = load_code(path, model.latent_dim, shape, model=model)
    if detail is not None and shape is None:
        raise InputError(f"{path}: holds a detail code, which a {model.kind} model does not have")
    return z, detail


@dataclass
class Timeline:
    """A timeline file, read for a model: the segments and how to join them."""

    segments: list[Segment]
    hold: list[bool]  # per segment: play its whole clip before its outgoing transition (mode "transitions")
    mode: str = "continuous"  # "continuous": each segment continues the motion; "transitions": joined latents
    via: str = "search"  # mode "transitions": searched, inertialized transitions, or the paper's crossfaded
    overlap: int = 4  # frames shared at each seam


MAX_POSITION_CM = 1e5  # a joint-position key's target: a kilometre from the clip's origin (float32 stays exact)
MAX_POSE_VALUE = 1e3  # a pose JSON's normalised values (the model's lie in [-1, 1])
MAX_TIMELINE_SEGMENTS = 1000  # about 50 minutes of 3-second clips; each is generated, and searched when keyed
TIMELINE_FIELDS = ("mode", "via", "overlap", "segments")  # a misspelt field is refused, not ignored
SEGMENT_FIELDS = ("latent", "keys", "joints", "hold")
POSE_FIELDS = ("pose", "frame", "joints")


def read_timeline(path: str | Path) -> dict:
    """A timeline JSON, its shape checked (module docstring): no model needed."""
    t = read_json(path, "timeline")
    if not isinstance(t, dict):
        raise InputError(f"{path}: a timeline is a JSON object with a 'segments' list (see README), not a "
                         f"{type(t).__name__}")
    _check_fields(str(path), t, TIMELINE_FIELDS)
    mode = t.get("mode", "continuous")
    if mode not in MODES:
        raise InputError(f"{path}: mode must be 'continuous' or 'transitions', not {t.get('mode')!r}")
    overlap, least = t.get("overlap", 4), 1 if mode == "continuous" else 0  # the paper's seams may cut
    if not isinstance(overlap, int) or isinstance(overlap, bool) or overlap < least:
        raise InputError(f"{path}: 'overlap' must be a whole number of frames >= {least}, not {overlap!r}")
    if t.get("via", "search") not in VIAS:
        raise InputError(f"{path}: via must be 'search' or 'paper', not {t.get('via')!r}")
    if mode == "continuous" and "via" in t:
        raise InputError(f"{path}: 'via' chooses how mode 'transitions' joins segments; continuous segments are "
                         "crossfaded (leave 'via' out, or set mode 'transitions')")
    if mode == "transitions" and t.get("via", "search") == "search" and "overlap" in t:
        raise InputError(f"{path}: 'overlap' is the crossfade of continuous segments and of via 'paper'; searched "
                         "transitions (via 'search') join clips without one")
    segs = t.get("segments")
    if not isinstance(segs, list) or not segs:
        raise InputError(f"{path}: 'segments' must be a non-empty list of segment objects")
    if len(segs) > MAX_TIMELINE_SEGMENTS:
        raise InputError(f"{path}: {len(segs)} segments; a timeline holds at most {MAX_TIMELINE_SEGMENTS} (join "
                         "longer animations from several timelines' BVH files)")
    for i, seg in enumerate(segs):
        _check_segment(f"{path}: segment {i}", seg)
    if mode == "continuous" and any(seg.get("hold", False) for seg in segs):
        raise InputError(f"{path}: 'hold' applies to mode 'transitions' (continuous segments always play through)")
    return t


def _check_fields(where: str, obj: dict, allowed: tuple[str, ...], doc: str = "README, Timeline format") -> None:
    unknown = sorted(set(obj) - set(allowed))
    if unknown:
        raise InputError(f"{where}: unknown field(s) {', '.join(map(repr, unknown))}; the fields are "
                         f"{', '.join(allowed)} (see {doc})")


def _check_segment(where: str, seg) -> None:
    if not isinstance(seg, dict):
        raise InputError(f"{where} must be an object with 'latent' (a file) or 'keys' (a list), not {seg!r}")
    _check_fields(where, seg, SEGMENT_FIELDS)
    if ("latent" in seg) == ("keys" in seg):
        raise InputError(f"{where} needs 'latent' (a clip made before) or 'keys' (a clip searched now), "
                         f"not {'both' if 'latent' in seg else 'neither'}")
    if "latent" in seg and not (isinstance(seg["latent"], str) and seg["latent"].strip()):
        raise InputError(f"{where}: 'latent' must be a latent file name")
    if "latent" in seg and "joints" in seg:
        raise InputError(f"{where}: 'joints' says which joints of the keys count; a 'latent' segment has no keys")
    if seg.get("joints") == []:
        raise InputError(f"{where}: 'joints' must name at least one joint (leave it out for every joint)")
    if "keys" in seg and not (isinstance(seg["keys"], list) and seg["keys"]
                              and all(isinstance(k, str) for k in seg["keys"])):
        raise InputError(f"{where}: 'keys' must be a non-empty list of keys (CLIP.bvh:FRAME or pose .json)")
    if len(seg.get("keys", [])) > MAX_KEYS:
        raise InputError(f"{where}: {len(seg['keys'])} keys; a segment takes at most {MAX_KEYS}")
    if "joints" in seg and not (isinstance(seg["joints"], list) and all(isinstance(j, str) for j in seg["joints"])):
        raise InputError(f"{where}: 'joints' must be a list of joint names")
    if not isinstance(seg.get("hold", False), bool):
        raise InputError(f"{where}: 'hold' must be true or false")


def load_timeline(path: str | Path, model, checked: dict | None = None) -> Timeline:
    """The timeline file at ``path`` for ``model`` (a loaded model file): its latents read and checked,
    its keys parsed (file names relative to the timeline's folder). ``checked``: the file's
    :func:`read_timeline` value, when the caller has already read it."""
    t = checked if checked is not None else read_timeline(path)
    base = Path(path).parent
    segments = []
    for seg in t["segments"]:
        if "latent" in seg:
            z, detail = load_model_code(model, base / seg["latent"])
            segments.append(Segment(z=z, detail=detail))
        else:
            keys = [parse_key(model.spec, k if Path(k).is_absolute() else str(base / k), seg.get("joints"))
                    for k in seg["keys"]]
            check_timed_keys(keys, model.spec.dim)  # two of the segment's keys on one frame: one would be missed
            segments.append(Segment(keys=keys))
    return Timeline(segments=segments, hold=[bool(s.get("hold", False)) for s in t["segments"]],
                    mode=t.get("mode", "continuous"), via=t.get("via", "search"), overlap=t.get("overlap", 4))
