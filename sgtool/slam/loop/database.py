"""Keyframe database for loop closure and relocalisation: per keyframe, what recognising and
registering it needs, small enough for thousands of keyframes.

Per keyframe (:class:`KeyframeEntry`): the pose the map believes, a downscaled point cloud with
normals and colours (camera frame), ORB keypoints with their depth, and the ORB descriptors'
words in a bag of binary words (:mod:`sgtool.slam.loop.vocabulary`) learnt online from the
run's own descriptors: learnt from the first keyframe, relearnt whenever the database doubles
(1, 2, 4, ... keyframes) up to ``vocab_freeze_at`` keyframes, then frozen. Appearance scores are
tf-idf weighted, L1-normalised bag-of-words vectors compared with the L1 score of DBoW2,
``s(a, b) = 1 - |a - b|_1 / 2 = sum_w min(a_w, b_w)`` (1 = same words, 0 = none shared).

Memory per keyframe with the defaults (3000 points, 500 ORB features): about 140 kB, see
:meth:`KeyframeEntry.nbytes` and docs/slam.md.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field, fields

import numpy as np

from sgtool.geometry.camera import Camera
from sgtool.slam.loop.vocabulary import DESCRIPTOR_BYTES, BinaryVocabulary

log = logging.getLogger(__name__)

STATE_VERSION = 1


@dataclass
class KeyframeEntry:
    """What the database keeps of one keyframe (or of a query frame, :meth:`describe`).

    Attributes:
        kf_id: processed-frame index of the keyframe (or of the query frame).
        c2w: [4, 4] float64 pose the map currently believes; None for a frame whose pose is
            unknown (relocalisation).
        points: [N, 3] float32 camera-frame metres, valid depth only, N <= max_points.
        normals: [N, 3] float32 unit normals (camera frame), facing the camera.
        colors: [N, 3] float32 in [0, 1].
        keypoints: [M, 2] float32 ORB pixel coordinates (x, y) in the described image.
        keypoint_xyz: [M, 3] float32 camera-frame metres, NaN where the depth is invalid or
            on a depth edge.
        descriptors: [M, 32] uint8 ORB descriptors.
        words: [M] int32 word of each descriptor under vocabulary ``vocab_version``.
        vocab_version: which vocabulary ``words`` belong to (-1: none yet).
    """

    kf_id: int
    c2w: np.ndarray | None
    points: np.ndarray
    normals: np.ndarray
    colors: np.ndarray
    keypoints: np.ndarray
    keypoint_xyz: np.ndarray
    descriptors: np.ndarray
    words: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int32))
    vocab_version: int = -1

    def nbytes(self) -> int:
        """Bytes held by this entry's arrays."""
        return sum(
            getattr(self, f.name).nbytes
            for f in fields(self)
            if isinstance(getattr(self, f.name), np.ndarray)
        )

    def to_dict(self) -> dict:
        """Plain types and numpy arrays (copies)."""
        out = {}
        for f in fields(self):
            v = getattr(self, f.name)
            out[f.name] = v.copy() if isinstance(v, np.ndarray) else v
        return out

    @classmethod
    def from_dict(cls, d: dict) -> KeyframeEntry:
        kw = {}
        for f in fields(cls):
            v = d[f.name]
            kw[f.name] = v.copy() if isinstance(v, np.ndarray) else v
        return cls(**kw)

    @property
    def num_valid_keypoints(self) -> int:
        """Keypoints with a 3D position."""
        return int(np.isfinite(self.keypoint_xyz[:, 0]).sum()) if len(self.keypoint_xyz) else 0


class KeyframeDatabase:
    """Keyframes by id, with their bag-of-words index.

    Args:
        camera: intrinsics of the images :meth:`describe` gets (the SLAM resolution); another
            resolution may be described by passing its own ``camera``.
        max_points: at most this many points per keyframe cloud (a regular pixel grid).
        num_features: ORB features per frame.
        num_words: vocabulary size K (fewer while there are fewer than 20 K descriptors).
        vocab_max_descriptors: descriptors sampled (seeded) to learn the vocabulary.
        vocab_freeze_at: the vocabulary is relearnt at 1, 2, 4, ... keyframes up to this many,
            then kept (relearning re-quantises every keyframe: cost grows with the database).
        vocab_iterations: k-majority rounds.
        orb_min_width: images narrower than this are upsampled by an integer factor for ORB
            (ORB's 31-pixel patches leave little of a 160-pixel-wide image).
        orb_fast_threshold: FAST corner threshold (grey levels 0-255).
        seed: seeds the vocabulary learning.
    """

    def __init__(
        self,
        camera: Camera,
        *,
        max_points: int = 3000,
        num_features: int = 500,
        num_words: int = 1000,
        vocab_max_descriptors: int = 20000,
        vocab_freeze_at: int = 256,
        vocab_iterations: int = 10,
        orb_min_width: int = 320,
        orb_fast_threshold: int = 10,
        seed: int = 0,
    ) -> None:
        if max_points < 1 or num_features < 1 or num_words < 1:
            raise ValueError("max_points, num_features and num_words must be positive")
        self.camera = camera
        self.max_points = int(max_points)
        self.num_features = int(num_features)
        self.num_words = int(num_words)
        self.vocab_max_descriptors = int(vocab_max_descriptors)
        self.vocab_freeze_at = int(vocab_freeze_at)
        self.vocab_iterations = int(vocab_iterations)
        self.orb_min_width = int(orb_min_width)
        self.orb_fast_threshold = int(orb_fast_threshold)
        self.seed = int(seed)
        self._entries: dict[int, KeyframeEntry] = {}
        self._order: list[int] = []  # insertion order = row of the count matrix
        self.vocabulary: BinaryVocabulary | None = None
        self.vocab_version = -1
        self._next_learn = 1  # learn the vocabulary when the database reaches this size
        self._counts = np.zeros((0, 0), dtype=np.uint16)  # [capacity, K] word counts
        self._doc_freq = np.zeros(0, dtype=np.int64)  # [K] keyframes holding each word
        self._orb = None

    # parameters --------------------------------------------------------------------------
    def params(self) -> dict:
        """Constructor keyword arguments (camera aside)."""
        return {
            "max_points": self.max_points,
            "num_features": self.num_features,
            "num_words": self.num_words,
            "vocab_max_descriptors": self.vocab_max_descriptors,
            "vocab_freeze_at": self.vocab_freeze_at,
            "vocab_iterations": self.vocab_iterations,
            "orb_min_width": self.orb_min_width,
            "orb_fast_threshold": self.orb_fast_threshold,
            "seed": self.seed,
        }

    # container ---------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self._order)

    def __contains__(self, kf_id: object) -> bool:
        return kf_id in self._entries

    def __getitem__(self, kf_id: int) -> KeyframeEntry:
        try:
            return self._entries[kf_id]
        except KeyError:
            raise KeyError(f"keyframe {kf_id} is not in the database") from None

    def ids(self) -> list[int]:
        """Keyframe ids in insertion order."""
        return list(self._order)

    def entries(self) -> list[KeyframeEntry]:
        return [self._entries[i] for i in self._order]

    # describe ----------------------------------------------------------------------------
    def describe(
        self,
        kf_id: int,
        rgb: np.ndarray,
        depth: np.ndarray,
        c2w: np.ndarray | None,
        *,
        camera: Camera | None = None,
    ) -> KeyframeEntry:
        """Build the entry of a frame (not added; see :meth:`add`).

        Args:
            kf_id: processed-frame index.
            rgb: [H, W, 3] float32 in [0, 1] (or uint8).
            depth: [H, W] float32 metres, 0 = invalid.
            c2w: [4, 4] believed pose, or None when unknown (relocalisation query).
            camera: intrinsics of these images when they are not at the database's camera
                resolution (e.g. the odometry resolution); None: ``self.camera``.

        Returns:
            the entry, its words under the current vocabulary.
        """
        from sgtool.slam.loop.features import backproject_cloud, orb_with_depth

        cam = self.camera if camera is None else camera
        rgb = np.asarray(rgb)
        depth = np.asarray(depth, dtype=np.float32)
        if rgb.shape != (cam.height, cam.width, 3) or depth.shape != (cam.height, cam.width):
            raise ValueError(
                f"describe expects rgb [{cam.height}, {cam.width}, 3] and depth "
                f"[{cam.height}, {cam.width}] (the camera's size), got {rgb.shape} and "
                f"{depth.shape}"
            )
        if c2w is not None:
            c2w = np.array(c2w, dtype=np.float64)
            if c2w.shape != (4, 4) or not np.isfinite(c2w).all():
                raise ValueError(f"c2w must be a finite [4, 4] matrix, got {c2w.shape}")
        depth = np.where(np.isfinite(depth) & (depth > 0), depth, 0.0).astype(np.float32)
        keypoints, keypoint_xyz, descriptors = orb_with_depth(
            rgb,
            depth,
            cam,
            num_features=self.num_features,
            min_width=self.orb_min_width,
            fast_threshold=self.orb_fast_threshold,
        )
        points, normals, colors = backproject_cloud(rgb, depth, cam, self.max_points)
        entry = KeyframeEntry(
            kf_id=int(kf_id),
            c2w=c2w,
            points=points,
            normals=normals,
            colors=colors,
            keypoints=keypoints,
            keypoint_xyz=keypoint_xyz,
            descriptors=descriptors,
        )
        self._quantize(entry)
        return entry

    # add / update ------------------------------------------------------------------------
    def add(self, entry: KeyframeEntry) -> None:
        """Add ``entry`` (its id must be new); may relearn the vocabulary (see the class)."""
        if entry.kf_id in self._entries:
            raise ValueError(f"keyframe {entry.kf_id} is already in the database")
        if entry.descriptors.ndim != 2 or entry.descriptors.shape[1:] != (DESCRIPTOR_BYTES,):
            raise ValueError(f"descriptors must be [M, 32] uint8, got {entry.descriptors.shape}")
        self._entries[entry.kf_id] = entry
        self._order.append(entry.kf_id)
        learn = self._next_learn <= len(self) <= self.vocab_freeze_at
        if learn and self._learn_vocabulary():
            self._next_learn = 2 * len(self)
        else:
            # always requantise: the entry may have been described by another database
            entry.words = (
                self.vocabulary.quantize(entry.descriptors) if self.vocabulary else entry.words
            )
            entry.vocab_version = self.vocab_version
            self._append_counts(entry)

    def update_poses(self, c2w_by_id: dict[int, np.ndarray]) -> None:
        """Set the believed pose of keyframes (after a pose-graph solve); ids must exist."""
        for kf_id, c2w in c2w_by_id.items():
            c2w = np.array(c2w, dtype=np.float64)
            if c2w.shape != (4, 4):
                raise ValueError(f"pose of keyframe {kf_id} must be [4, 4], got {c2w.shape}")
            self[kf_id].c2w = c2w

    def nbytes(self) -> int:
        """Bytes held: entries, vocabulary and the word-count index."""
        total = sum(e.nbytes() for e in self._entries.values())
        if self.vocabulary is not None:
            total += self.vocabulary.words.nbytes + self.vocabulary._word_bits.nbytes
        return total + self._counts.nbytes + self._doc_freq.nbytes

    # bag of words ------------------------------------------------------------------------
    def words_of(self, entry: KeyframeEntry) -> np.ndarray:
        """[M] int32 words of ``entry`` under the current vocabulary (requantised if stale)."""
        if self.vocabulary is None:
            return np.zeros(0, dtype=np.int32)
        if entry.vocab_version == self.vocab_version:
            return entry.words
        return self.vocabulary.quantize(entry.descriptors)

    def appearance_scores(self, query: KeyframeEntry) -> tuple[np.ndarray, np.ndarray]:
        """tf-idf L1 score of ``query`` against every keyframe (pose ignored).

        Returns:
            ids [N] int64 (insertion order) and scores [N] float64 in [0, 1].
        """
        n = len(self)
        ids = np.asarray(self._order, dtype=np.int64)
        if n == 0 or self.vocabulary is None:
            return ids, np.zeros(n, dtype=np.float64)
        k = len(self.vocabulary)
        qwords = self.words_of(query)
        qcount = np.bincount(qwords, minlength=k).astype(np.float64)
        present = np.flatnonzero(qcount)
        # smoothed idf: a word every keyframe holds weighs 0
        idf = np.log((1.0 + n) / (1.0 + self._doc_freq.astype(np.float64)))
        qv = qcount[present] * idf[present]
        qnorm = qv.sum()
        if qnorm <= 0:
            return ids, np.zeros(n, dtype=np.float64)
        qv /= qnorm
        counts = self._counts[:n]
        row_norm = counts.astype(np.float64) @ idf  # [N]
        sub = counts[:, present].astype(np.float64) * idf[present][None, :]
        with np.errstate(invalid="ignore", divide="ignore"):
            sub = np.where(row_norm[:, None] > 0, sub / row_norm[:, None], 0.0)
        scores = np.minimum(sub, qv[None, :]).sum(axis=1)
        return ids, scores

    def _quantize(self, entry: KeyframeEntry) -> None:
        if self.vocabulary is not None and entry.vocab_version != self.vocab_version:
            entry.words = self.vocabulary.quantize(entry.descriptors)
            entry.vocab_version = self.vocab_version

    def _append_counts(self, entry: KeyframeEntry) -> None:
        k = len(self.vocabulary) if self.vocabulary is not None else 0
        row = len(self) - 1
        if self._counts.shape[0] <= row or self._counts.shape[1] != k:
            grown = np.zeros((max(16, 2 * self._counts.shape[0], row + 1), k), dtype=np.uint16)
            if self._counts.shape[1] == k:
                grown[: self._counts.shape[0]] = self._counts
            self._counts = grown
        c = np.bincount(entry.words, minlength=k)
        self._counts[row] = np.minimum(c, np.iinfo(np.uint16).max).astype(np.uint16)
        self._doc_freq += c > 0

    def _learn_vocabulary(self) -> bool:
        """Relearn the words from (a seeded sample of) every keyframe's descriptors and
        requantise every keyframe; False (nothing changed) while there are no descriptors."""
        desc = np.concatenate([self._entries[i].descriptors for i in self._order], axis=0)
        if not len(desc):
            return False
        if len(desc) > self.vocab_max_descriptors:
            rng = np.random.default_rng(self.seed + 1)
            desc = desc[np.sort(rng.choice(len(desc), self.vocab_max_descriptors, replace=False))]
        k = max(1, min(self.num_words, math.ceil(len(desc) / 20)))
        self.vocabulary = BinaryVocabulary.learn(
            desc, k, iterations=self.vocab_iterations, seed=self.seed
        )
        self.vocab_version += 1
        log.debug(
            "loop vocabulary %d: %d words from %d descriptors (%d keyframes)",
            self.vocab_version,
            len(self.vocabulary),
            len(desc),
            len(self),
        )
        self._rebuild_index()
        return True

    def _rebuild_index(self) -> None:
        k = len(self.vocabulary) if self.vocabulary is not None else 0
        self._counts = np.zeros((max(16, len(self)), k), dtype=np.uint16)
        self._doc_freq = np.zeros(k, dtype=np.int64)
        order, self._order = self._order, []
        for kf_id in order:
            self._order.append(kf_id)
            entry = self._entries[kf_id]
            self._quantize(entry)
            self._append_counts(entry)

    # checkpoints -------------------------------------------------------------------------
    def state_dict(self) -> dict:
        """Everything needed to continue exactly: numpy arrays and plain types (copies)."""
        return {
            "version": STATE_VERSION,
            "params": self.params(),
            "entries": [self._entries[i].to_dict() for i in self._order],
            "vocabulary": None if self.vocabulary is None else self.vocabulary.words.copy(),
            "vocab_version": self.vocab_version,
            "next_learn": self._next_learn,
        }

    @classmethod
    def from_state_dict(cls, d: dict, camera: Camera) -> KeyframeDatabase:
        """The database :meth:`state_dict` saved (``camera``: the run's SLAM camera)."""
        if d.get("version") != STATE_VERSION:
            raise ValueError(
                f"keyframe database state version {d.get('version')!r}, expected {STATE_VERSION}"
            )
        db = cls(camera, **d["params"])
        if d["vocabulary"] is not None:
            db.vocabulary = BinaryVocabulary(np.array(d["vocabulary"], dtype=np.uint8))
        db.vocab_version = int(d["vocab_version"])
        db._next_learn = int(d["next_learn"])
        for ed in d["entries"]:
            entry = KeyframeEntry.from_dict(ed)
            db._entries[entry.kf_id] = entry
            db._order.append(entry.kf_id)
        db._rebuild_index()
        return db
