"""A bag of binary words learnt online from a run's own ORB descriptors (no learnt weights).

The vocabulary is a tree (as DBoW2's): the descriptors are split into ``branching`` clusters
by k-majority clustering (k-means for binary vectors under the Hamming distance: assign each
descriptor to its nearest centre, then set every bit of a centre to its members' majority
bit; k-means++ seeding), each cluster again, ``depth`` levels deep; the leaves are the words.
A descriptor's word is found by descending from the root to the nearest child at each level
(``branching x depth`` distances instead of one per word). Everything is exact integer
arithmetic (Hamming distances as a float32 product of 0/1 bit matrices while learning, exact
below 2**24; XOR + popcount when quantising) with first-index tie breaking, so results do
not depend on the BLAS, the thread count or the SIMD width.
"""

from __future__ import annotations

import numpy as np

DESCRIPTOR_BYTES = 32  # ORB: 256 bits
_CHUNK = 4096  # descriptors per distance block


def unpack_bits(descriptors: np.ndarray) -> np.ndarray:
    """[D, 32] uint8 -> [D, 256] float32 of 0/1 bits."""
    return np.unpackbits(np.ascontiguousarray(descriptors, dtype=np.uint8), axis=1).astype(
        np.float32
    )


def hamming(
    bits: np.ndarray, centre_bits: np.ndarray, ones: np.ndarray | None = None
) -> np.ndarray:
    """[D, 256] x [K, 256] 0/1 float32 -> [D, K] float32 Hamming distances (exact);
    ``ones`` [D]: the rows' bit counts, when already known."""
    ones = bits.sum(axis=1) if ones is None else ones
    return ones[:, None] + centre_bits.sum(axis=1)[None, :] - 2.0 * (bits @ centre_bits.T)


def nearest_words(
    bits: np.ndarray, word_bits: np.ndarray, ones: np.ndarray | None = None
) -> np.ndarray:
    """Index of the nearest centre (Hamming) of every descriptor; ties go to the lower index.

    Args:
        bits: [D, 256] float32 0/1 (:func:`unpack_bits`).
        word_bits: [K, 256] float32 0/1.
        ones: [D] bit counts of ``bits`` (float32), or None.

    Returns:
        [D] int64 centre indices.
    """
    ones = bits.sum(axis=1) if ones is None else ones
    out = np.empty(len(bits), dtype=np.int64)
    for start in range(0, len(bits), _CHUNK):
        block = slice(start, start + _CHUNK)
        out[block] = np.argmin(hamming(bits[block], word_bits, ones[block]), axis=1)
    return out


def _kmeanspp_init(
    bits: np.ndarray, k: int, rng: np.random.Generator, ones: np.ndarray | None = None
) -> np.ndarray:
    """k-means++ seeding under the Hamming distance: [D, 256] 0/1 -> [<= k, 256] centres
    (each next centre drawn with probability ~ squared distance to the nearest so far);
    ``ones`` [D]: the rows' bit counts, when already known."""
    ones = bits.sum(axis=1) if ones is None else ones
    chosen = [int(rng.integers(len(bits)))]
    nearest = ones + ones[chosen[0]] - 2.0 * (bits @ bits[chosen[0]])
    while len(chosen) < k:
        w = nearest.astype(np.float64) ** 2
        total = w.sum()
        if total <= 0:
            break  # every descriptor is already a centre
        j = int(rng.choice(len(bits), p=w / total))
        chosen.append(j)
        nearest = np.minimum(nearest, ones + ones[j] - 2.0 * (bits @ bits[j]))
    return bits[chosen].copy()


def k_majority(
    bits: np.ndarray, k: int, *, iterations: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """k-majority clustering of [D, 256] 0/1 bits into <= k centres.

    Returns:
        centres [K', 256] float32 0/1 and the assignment [D] int64.
    """
    ones_d = bits.sum(axis=1)  # [D] bit counts, exact
    centres = _kmeanspp_init(bits, k, rng, ones_d)
    k = len(centres)
    assign = nearest_words(bits, centres, ones_d)
    for _ in range(iterations):
        counts = np.bincount(assign, minlength=k).astype(np.float32)  # [K]
        onehot = np.zeros((k, len(bits)), dtype=np.float32)
        onehot[assign, np.arange(len(bits))] = 1.0
        ones = onehot @ bits  # [K, 256] bit counts per centre: integers, exact in float32
        # majority bit; a tie keeps the centre's bit; an empty centre stays put
        majority = np.where(
            2 * ones > counts[:, None],
            1.0,
            np.where(2 * ones < counts[:, None], 0.0, centres),
        ).astype(np.float32)
        centres = np.where((counts > 0)[:, None], majority, centres).astype(np.float32)
        new = nearest_words(bits, centres, ones_d)
        if np.array_equal(new, assign):
            break
        assign = new
    return centres, assign


class BinaryVocabulary:
    """A vocabulary tree of binary words.

    Args:
        centres: [Nn, 32] uint8 node centres (node 0, the root, has a meaningless centre).
        children: [Nn, B] int32 child node ids, -1 where none (leaves have none).
        node_word: [Nn] int32 word id of each leaf node, -1 for inner nodes.
    """

    def __init__(self, centres: np.ndarray, children: np.ndarray, node_word: np.ndarray):
        self.centres = np.ascontiguousarray(centres, dtype=np.uint8)
        self.children = np.ascontiguousarray(children, dtype=np.int32)
        self.node_word = np.ascontiguousarray(node_word, dtype=np.int32)
        if self.centres.ndim != 2 or self.centres.shape[1] != DESCRIPTOR_BYTES:
            raise ValueError(f"centres must be [N, 32] uint8, got {self.centres.shape}")
        if len(self.children) != len(self.centres) or len(self.node_word) != len(self.centres):
            raise ValueError("centres, children and node_word must have one row per node")
        self._c64 = self.centres.view(np.uint64)  # [Nn, 4]
        self._num_words = int(self.node_word.max()) + 1 if len(self.node_word) else 0
        if self._num_words < 1:
            raise ValueError("a vocabulary needs at least one word")

    def __len__(self) -> int:
        return self._num_words

    @property
    def words(self) -> np.ndarray:
        """[K, 32] uint8 centres of the words (leaves), in word order."""
        leaves = np.flatnonzero(self.node_word >= 0)
        return self.centres[leaves[np.argsort(self.node_word[leaves])]]

    @property
    def nbytes(self) -> int:
        return self.centres.nbytes + self.children.nbytes + self.node_word.nbytes

    def arrays(self) -> dict:
        """Plain numpy arrays (copies) for checkpoints; ``BinaryVocabulary(**arrays)``."""
        return {
            "centres": self.centres.copy(),
            "children": self.children.copy(),
            "node_word": self.node_word.copy(),
        }

    def quantize(self, descriptors: np.ndarray) -> np.ndarray:
        """Word id of every descriptor: [M, 32] uint8 -> [M] int32 (descent from the root to
        the nearest child, Hamming distances by XOR + popcount on 64-bit words)."""
        if not len(descriptors):
            return np.zeros(0, dtype=np.int32)
        d64 = np.ascontiguousarray(descriptors, dtype=np.uint8).view(np.uint64)  # [M, 4]
        node = np.zeros(len(d64), dtype=np.int64)
        while True:
            kids = self.children[node]  # [M, B]
            idx = np.flatnonzero(kids[:, 0] >= 0)
            if not len(idx):
                break
            k = kids[idx]
            dist = np.bitwise_count(self._c64[np.maximum(k, 0)] ^ d64[idx, None, :]).sum(axis=2)
            dist = np.where(k >= 0, dist, 1 << 20)
            node[idx] = k[np.arange(len(idx)), np.argmin(dist, axis=1)]
        return self.node_word[node].astype(np.int32)

    @classmethod
    def learn(
        cls,
        descriptors: np.ndarray,
        *,
        branching: int = 10,
        depth: int = 3,
        iterations: int = 10,
        seed: int = 0,
    ) -> BinaryVocabulary:
        """Learn a tree of at most ``branching ** depth`` words from ``descriptors``.

        Args:
            descriptors: [D, 32] uint8, D > 0.
            branching: children per node.
            depth: levels below the root.
            iterations: k-majority rounds per node (stops early when nothing moves).
            seed: seeds the k-means++ seeding of every node.

        Returns:
            the vocabulary; the same for the same descriptors in any order and the same seed.
        """
        desc = np.ascontiguousarray(descriptors, dtype=np.uint8)
        if desc.ndim != 2 or desc.shape[1] != DESCRIPTOR_BYTES or not len(desc):
            raise ValueError(f"descriptors must be [D, 32] uint8 with D > 0, got {desc.shape}")
        desc = desc[np.lexsort(desc.T[::-1])]  # sorted rows: independent of input order
        bits = unpack_bits(desc)
        rng = np.random.default_rng(seed)
        centres = [np.zeros(256, np.float32)]
        children = [[-1] * branching]
        node_word = [-1]
        queue = [(0, np.arange(len(bits)), 0)]  # breadth first: (node, members, level)
        while queue:
            node, members, level = queue.pop(0)
            if level == depth or not (desc[members] != desc[members[:1]]).any():
                node_word[node] = 0  # a leaf; numbered below
                continue
            c, assign = k_majority(bits[members], branching, iterations=iterations, rng=rng)
            for b in range(len(c)):
                child = len(centres)
                centres.append(c[b])
                children.append([-1] * branching)
                node_word.append(-1)
                children[node][b] = child
                queue.append((child, members[assign == b], level + 1))
        node_word = np.array(node_word, dtype=np.int32)
        leaves = np.flatnonzero(node_word >= 0)
        node_word[:] = -1
        node_word[leaves] = np.arange(len(leaves), dtype=np.int32)
        packed = np.packbits(np.array(centres).astype(np.uint8), axis=1)
        return cls(packed, np.array(children, dtype=np.int32), node_word)
