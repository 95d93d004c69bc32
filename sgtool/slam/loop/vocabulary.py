"""A flat bag of binary words learnt online from a run's own ORB descriptors (no learnt weights).

Words are 256-bit centroids found by k-majority clustering (k-means for binary vectors under
the Hamming distance: assign each descriptor to its nearest word, then set every bit of a word
to the majority bit of its members). Everything here is exact integer arithmetic (Hamming
distances through a float32 product of 0/1 bit matrices, exact below 2**24) with first-index
tie breaking, so results do not depend on the BLAS, the thread count or the SIMD width.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

DESCRIPTOR_BYTES = 32  # ORB: 256 bits
_CHUNK = 4096  # descriptors per distance block (4096 x K float32)


def unpack_bits(descriptors: np.ndarray) -> np.ndarray:
    """[D, 32] uint8 -> [D, 256] float32 of 0/1 bits."""
    return np.unpackbits(np.ascontiguousarray(descriptors, dtype=np.uint8), axis=1).astype(
        np.float32
    )


def nearest_words(bits: np.ndarray, word_bits: np.ndarray) -> np.ndarray:
    """Index of the nearest word (Hamming) of every descriptor; ties go to the lower index.

    Args:
        bits: [D, 256] float32 0/1 (:func:`unpack_bits`).
        word_bits: [K, 256] float32 0/1.

    Returns:
        [D] int64 word indices.
    """
    out = np.empty(len(bits), dtype=np.int64)
    word_ones = word_bits.sum(axis=1)  # [K]
    for start in range(0, len(bits), _CHUNK):
        b = bits[start : start + _CHUNK]
        # hamming = |a| + |w| - 2 a.w ; integers < 2**24, so float32 is exact
        dist = b.sum(axis=1, keepdims=True) + word_ones[None, :] - 2.0 * (b @ word_bits.T)
        out[start : start + len(b)] = np.argmin(dist, axis=1)
    return out


def _kmeanspp_init(bits: np.ndarray, k: int, seed: int) -> np.ndarray:
    """k-means++ seeding under the Hamming distance: [D, 256] 0/1 -> [<= k, 256] words."""
    rng = np.random.default_rng(seed)
    ones = bits.sum(axis=1)
    chosen = [int(rng.integers(len(bits)))]
    nearest = ones + ones[chosen[0]] - 2.0 * (bits @ bits[chosen[0]])
    while len(chosen) < k:
        w = nearest.astype(np.float64) ** 2
        total = w.sum()
        if total <= 0:
            break  # every descriptor is already a word
        j = int(rng.choice(len(bits), p=w / total))
        chosen.append(j)
        nearest = np.minimum(nearest, ones + ones[j] - 2.0 * (bits @ bits[j]))
    return bits[chosen].copy()


@dataclass
class BinaryVocabulary:
    """K binary words.

    Attributes:
        words: [K, 32] uint8 word centroids (packed bits, ORB layout).
    """

    words: np.ndarray

    def __post_init__(self) -> None:
        self.words = np.ascontiguousarray(self.words, dtype=np.uint8)
        if self.words.ndim != 2 or self.words.shape[1] != DESCRIPTOR_BYTES or not len(self.words):
            raise ValueError(f"words must be [K, 32] uint8 with K > 0, got {self.words.shape}")
        self._word_bits = unpack_bits(self.words)

    def __len__(self) -> int:
        return len(self.words)

    def quantize(self, descriptors: np.ndarray) -> np.ndarray:
        """Word id of every descriptor: [M, 32] uint8 -> [M] int32."""
        if not len(descriptors):
            return np.zeros(0, dtype=np.int32)
        return nearest_words(unpack_bits(descriptors), self._word_bits).astype(np.int32)

    @classmethod
    def learn(
        cls, descriptors: np.ndarray, num_words: int, *, iterations: int = 10, seed: int = 0
    ) -> BinaryVocabulary:
        """k-majority clustering of ``descriptors`` into at most ``num_words`` words.

        Args:
            descriptors: [D, 32] uint8, D > 0.
            num_words: K; fewer when there are fewer distinct descriptors.
            iterations: at most this many assign/update rounds (stops when nothing moves).
            seed: seeds the choice of the initial words (k-means++ seeding over the distinct
            descriptors: each next word drawn with probability ~ squared Hamming distance to
            the nearest word so far).

        Returns:
            the vocabulary; deterministic for the same inputs.
        """
        desc = np.ascontiguousarray(descriptors, dtype=np.uint8)
        if desc.ndim != 2 or desc.shape[1] != DESCRIPTOR_BYTES or not len(desc):
            raise ValueError(f"descriptors must be [D, 32] uint8 with D > 0, got {desc.shape}")
        distinct = np.unique(desc, axis=0)  # sorted rows: independent of input order
        word_bits = _kmeanspp_init(unpack_bits(distinct), num_words, seed)
        k = len(word_bits)
        bits = unpack_bits(desc)
        assign = None
        for _ in range(iterations):
            new = nearest_words(bits, word_bits)
            if assign is not None and np.array_equal(new, assign):
                break
            assign = new
            counts = np.bincount(assign, minlength=k).astype(np.float32)  # [K]
            order = np.argsort(assign, kind="stable")
            present = np.flatnonzero(counts)
            starts = np.concatenate([[0], np.cumsum(counts[present])[:-1]]).astype(np.int64)
            ones = np.zeros((k, bits.shape[1]), dtype=np.float32)
            ones[present] = np.add.reduceat(bits[order], starts, axis=0)  # exact integer sums
            filled = counts > 0
            # majority bit; a tie keeps the word's current bit; an empty word stays put
            majority = np.where(
                2 * ones > counts[:, None],
                1.0,
                np.where(2 * ones < counts[:, None], 0.0, word_bits),
            )
            word_bits = np.where(filled[:, None], majority, word_bits).astype(np.float32)
        words = np.packbits(word_bits.astype(np.uint8), axis=1)
        return cls(words)
