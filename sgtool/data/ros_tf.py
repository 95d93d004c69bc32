"""Ground-truth camera poses from a bag's ``/tf`` and ``/tf_static`` (``tf2_msgs/TFMessage``).

The colour camera's frame (its images' ``header.frame_id``, e.g. ``camera_rgb_optical_frame``)
is followed up the transform tree to its root (``world`` / ``map`` / ``odom``). Each link is
either static (``/tf_static``, or a ``/tf`` link whose value never changes) or moving; a
moving link is interpolated at each frame's colour stamp (slerp of the rotation, linear
translation) between its two nearest samples, and held at its first / last sample up to
:data:`MAX_TF_HOLD_S` outside them (never extrapolated). The composed root -> camera transform
is the frame's camera-to-world pose (OpenCV axes, as a ROS optical frame has).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from sgtool.data.tum import quat_to_matrix

log = logging.getLogger(__name__)

TF_TYPE = "tf2_msgs/msg/TFMessage"
TF_TOPICS = ("/tf", "/tf_static")
#: a frame stamp this far (s) before the first / after the last sample of a link still gets one
MAX_TF_HOLD_S = 0.05
#: a /tf link whose samples differ by less than this (m, and quaternion components) is static
_CONST_TOL = 1e-12


@dataclass
class Link:
    """The transform parent <- child: samples of (translation [3], quaternion xyzw [4])."""

    parent: str
    static: bool = False
    t: list[float] = field(default_factory=list)
    trans: list[np.ndarray] = field(default_factory=list)
    quat: list[np.ndarray] = field(default_factory=list)


def frame_name(frame_id: str) -> str:
    """A tf frame id without ROS 1's leading slash."""
    return frame_id.lstrip("/")


def has_tf(topics: dict[str, str]) -> bool:
    return topics.get("/tf") == TF_TYPE


def read_links(bag, warnings: list[str]) -> dict[str, Link]:
    """child frame -> its :class:`Link`, from ``/tf_static`` and ``/tf``."""
    links: dict[str, Link] = {}
    for topic in TF_TOPICS:
        if bag.topics.get(topic) != TF_TYPE or not bag.counts.get(topic):
            continue
        for item in bag.scan(topic, keep=True):
            for tr in item.msg.transforms:
                child, parent = frame_name(tr.child_frame_id), frame_name(tr.header.frame_id)
                link = links.setdefault(child, Link(parent, static=topic == "/tf_static"))
                if link.parent != parent:
                    warnings.append(
                        f"{topic}: frame {child} has two parents ({link.parent}, {parent}); "
                        f"{parent} ignored"
                    )
                    continue
                if link.static and topic == "/tf":
                    continue  # /tf_static wins over a /tf copy of the same link
                s = tr.header.stamp
                v, q = tr.transform.translation, tr.transform.rotation
                q = np.array([q.x, q.y, q.z, q.w], dtype=np.float64)
                link.t.append(s.sec + s.nanosec * 1e-9)
                link.trans.append(np.array([v.x, v.y, v.z], dtype=np.float64))
                link.quat.append(q / np.linalg.norm(q))
    for link in links.values():
        if not link.static and _constant(link):
            link.static = True
    return links


def _constant(link: Link) -> bool:
    q0 = link.quat[0]
    return all(
        np.abs(v - link.trans[0]).max() < _CONST_TOL
        and min(np.abs(q - q0).max(), np.abs(q + q0).max()) < _CONST_TOL
        for v, q in zip(link.trans, link.quat, strict=True)
    )


def slerp(q0: np.ndarray, q1: np.ndarray, a: float) -> np.ndarray:
    """Spherical interpolation of unit quaternions [4] (xyzw), ``a`` in [0, 1]."""
    d = float(np.dot(q0, q1))
    if d < 0.0:  # the shorter arc
        q1, d = -q1, -d
    if d > 1.0 - 1e-12:
        q = q0 + a * (q1 - q0)
        return q / np.linalg.norm(q)
    theta = np.arccos(min(d, 1.0))
    s = np.sin(theta)
    return (np.sin((1.0 - a) * theta) * q0 + np.sin(a * theta) * q1) / s


def link_at(link: Link, ts: np.ndarray) -> list[np.ndarray | None]:
    """The link's [4, 4] parent <- child transform at each stamp [N] s (None: no sample near)."""
    if link.static:
        m = quat_to_matrix(link.trans[-1], link.quat[-1])
        return [m] * len(ts)
    order = np.argsort(np.asarray(link.t), kind="stable")
    t = np.asarray(link.t)[order]
    trans = [link.trans[k] for k in order]
    quat = [link.quat[k] for k in order]
    out: list[np.ndarray | None] = []
    for x in ts:
        if x < t[0] - MAX_TF_HOLD_S or x > t[-1] + MAX_TF_HOLD_S:
            out.append(None)
            continue
        if x <= t[0] or x >= t[-1]:  # held at the end sample, not extrapolated
            k = 0 if x <= t[0] else len(t) - 1
            out.append(quat_to_matrix(trans[k], quat[k]))
            continue
        j = int(np.searchsorted(t, x, side="right"))  # t[j - 1] <= x < t[j]
        t0, t1 = t[j - 1], t[j]
        a = 0.0 if t1 == t0 else (x - t0) / (t1 - t0)
        v = trans[j - 1] + a * (trans[j] - trans[j - 1])
        out.append(quat_to_matrix(v, slerp(quat[j - 1], quat[j], a)))
    return out


def chain_to_root(links: dict[str, Link], camera_frame: str) -> tuple[list[str], str | None]:
    """The frames from the camera up to its root, or (chain so far, why it is broken)."""
    if camera_frame not in links:
        known = ", ".join(f"{lk.parent} -> {c}" for c, lk in sorted(links.items())) or "nothing"
        return [camera_frame], (
            f"no transform to the colour camera's frame {camera_frame} (/tf and /tf_static "
            f"hold {known})"
        )
    chain = [camera_frame]
    while chain[-1] in links:
        parent = links[chain[-1]].parent
        if parent in chain:
            return chain, f"the tf tree has a cycle through {parent}"
        chain.append(parent)
    top = chain[-1]
    roots = sorted({lk.parent for lk in links.values()} - set(links) - {top})
    moving = any(not links[c].static for c in chain[:-1])
    if roots and not moving:
        return chain, (
            f"no transform connects {top} (the top of {camera_frame}'s chain) to "
            f"{' / '.join(roots)}: the link {roots[0]} -> ... -> {top} is missing"
        )
    return chain, None


def read_tf_poses(
    bag, camera_frame: str, t_frames: np.ndarray
) -> tuple[list[np.ndarray | None], str | None, list[str]]:
    """Ground-truth c2w [4, 4] per frame stamp [N] s from the bag's /tf tree.

    Returns (poses, source (None: no ground truth), warnings)."""
    warnings: list[str] = []
    none: list[np.ndarray | None] = [None] * len(t_frames)
    camera_frame = frame_name(camera_frame or "")
    if not camera_frame:
        return none, None, ["/tf: the colour images have no header.frame_id; no ground truth"]
    links = read_links(bag, warnings)
    chain, broken = chain_to_root(links, camera_frame)
    if broken:
        msg = f"/tf gives no ground truth: {broken}"
        log.warning("%s: %s", bag.path, msg)
        return none, None, warnings + [msg]
    poses = [np.eye(4) for _ in t_frames]
    ok = np.ones(len(t_frames), dtype=bool)
    for child in chain[:-1]:  # root <- ... <- camera: left-multiply from the camera up
        for i, m in enumerate(link_at(links[child], np.asarray(t_frames, dtype=np.float64))):
            if m is None:
                ok[i] = False
            else:
                poses[i] = m @ poses[i]
    out: list[np.ndarray | None] = [p if k else None for p, k in zip(poses, ok, strict=True)]
    root = chain[-1]
    if not camera_frame.endswith("optical_frame"):
        warnings.append(
            f"/tf: camera frame {camera_frame} is not an *_optical_frame; its ground truth is "
            "taken to have OpenCV axes (z forward, y down)"
        )
    missing = int((~ok).sum())
    if missing:
        warnings.append(
            f"{missing} frames have no {root} -> {camera_frame} transform in /tf within "
            f"{MAX_TF_HOLD_S * 1000:g} ms"
        )
    if missing == len(out):
        return none, None, warnings
    return out, f"tf {root} -> {camera_frame}", warnings
