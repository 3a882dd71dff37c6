"""Appearance retrieval over keyframes: which old keyframe does the current frame look like?

``LoopDetector`` is the interface the SLAM talks to; a learned detector (e.g. MASt3R features with
ASMK, as in the paper) can implement it later. The default, ``OrbBowDetector``, needs no weights:

Scheme — a selective match kernel over binary words (SMK, Tolias et al. 2013, the non-aggregated
sibling of the ASMK the paper uses), with a DBoW2-style vocabulary (Gálvez-López & Tardós 2012):
- ORB descriptors (256 bit) of every keyframe are stored.
- The vocabulary is a hierarchical k-majority tree (up to ``branching``^``depth`` leaves = words):
  k-means on Hamming distance with bitwise-majority centres, k-means++ seeding from a seeded
  generator; a node is split only while its children get ``min_word_descriptors`` descriptors on
  average, so a small training set gives a coarser vocabulary instead of words of one descriptor.
- It is trained online on the keyframes' own descriptors, at fixed points of the keyframe count —
  whenever the count has doubled since the last training (1, 2, 4, 8, ...) until
  ``freeze_after`` keyframes, then never again — and every stored keyframe is re-encoded. Training
  and scores therefore depend only on the sequence of keyframes added: same input, same scores.
- Two images are compared word by word: every pair of descriptors (a, b) that fall in the same
  word w contributes idf_w · σ(h(a, b)), σ(h) = (1 − h/h_t)^α for Hamming distance h < h_t, else 0.
  The kernel is normalised by both images' self-similarity (s = 1 for identical images, 0 when
  nothing is shared; similar-looking images of one room land near 0.01-0.1). The Hamming test inside
  each word is what makes it selective: a plain word histogram (tried first) scores unrelated
  images of one room almost as high as overlapping ones, because coarse words collide at random.
- idf_w = ln(1 + N / n_w) over the N keyframes at training time (a word in every keyframe keeps a
  small positive weight, so the smoothed form works from the second keyframe on).

A query ranks all keyframes except the ``exclude_recent`` most recently added ones (those are
the current neighbourhood, not a loop).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property
from typing import Protocol

import numpy as np

from slam.loop.features import FrameFeatures, OrbParams, extract_orb
from slam.types import Intrinsics


@dataclass(frozen=True)
class RetrievalCandidate:
    """A keyframe proposed as a loop, with its appearance similarity to the query."""

    kf_id: int
    similarity: float


class LoopDetector(Protocol):
    """What the SLAM needs from a place-recognition back-end."""

    def add_keyframe(self, kf_id: int, color: np.ndarray, depth: np.ndarray, intrinsics: Intrinsics) -> None:
        """Index a new keyframe (uint8 RGB, float32 metres)."""

    def query(
        self, color: np.ndarray, depth: np.ndarray, intrinsics: Intrinsics, top_k: int | None = None
    ) -> list[RetrievalCandidate]:
        """Keyframes ranked by similarity to this frame, best first, without the most recent ones."""


@dataclass(frozen=True)
class RetrievalParams:
    """Settings of the ORB bag-of-words detector."""

    orb: OrbParams = field(default_factory=OrbParams)
    branching: int = 10  # k of the k-majority tree
    depth: int = 3  # levels: up to branching**depth words
    kmeans_iterations: int = 10
    min_word_descriptors: int = 10  # a node is split only if each child gets this many on average
    max_train_descriptors: int = 50_000  # evenly strided subsample used for training
    freeze_after: int = 64  # no retraining once this many keyframes were seen at a training
    exclude_recent: int = 5  # the last keyframes added are never candidates
    min_similarity: float = 0.0  # candidates below are dropped (the SLAM applies its s_r)
    hamming_threshold: int = 64  # h_t: descriptor pairs farther apart than this do not count
    selectivity: float = 3.0  # alpha
    seed: int = 0


class OrbBowDetector:
    """ORB binary words + selective match kernel, vocabulary trained online (module docstring)."""

    def __init__(self, params: RetrievalParams = RetrievalParams()):
        self.params = params
        self._ids: list[int] = []
        self._features: dict[int, FrameFeatures] = {}
        self._vocab: _Vocabulary | None = None
        self._trained_at = 0
        self._encoded: dict[int, _Encoded] = {}

    def __len__(self) -> int:
        return len(self._ids)

    @property
    def trained_at(self) -> int:
        """Keyframes indexed when the vocabulary was last trained (0 before the first keyframe)."""
        return self._trained_at

    def features(self, kf_id: int) -> FrameFeatures:
        """The ORB features stored for a keyframe (reusable by relocalization)."""
        return self._features[kf_id]

    def add_keyframe(self, kf_id: int, color: np.ndarray, depth: np.ndarray, intrinsics: Intrinsics) -> None:
        """Index a keyframe by its colour image (depth and intrinsics are not used by ORB words)."""
        self.add_features(kf_id, extract_orb(color, self.params.orb))

    def add_features(self, kf_id: int, feats: FrameFeatures) -> None:
        """Index a keyframe from already extracted ORB features."""
        if kf_id in self._features:
            raise ValueError(f"keyframe {kf_id} is already indexed")
        self._ids.append(kf_id)
        self._features[kf_id] = feats
        n = len(self._ids)
        if self._trained_at < self.params.freeze_after and n >= 2 * self._trained_at:
            self._train()
        else:
            self._encoded[kf_id] = self._vocab.encode(feats.descriptors)

    def query(
        self, color: np.ndarray, depth: np.ndarray, intrinsics: Intrinsics, top_k: int | None = None
    ) -> list[RetrievalCandidate]:
        """Rank the keyframes for this colour image (depth and intrinsics are not used)."""
        return self.query_features(extract_orb(color, self.params.orb), top_k)

    def query_features(self, feats: FrameFeatures, top_k: int | None = None) -> list[RetrievalCandidate]:
        """``query`` from already extracted ORB features."""
        pool = self._ids[: max(len(self._ids) - self.params.exclude_recent, 0)]
        if not pool:
            return []
        q = self._vocab.encode(feats.descriptors)
        scores = self._vocab.similarities(q, [self._encoded[k] for k in pool])
        out = [RetrievalCandidate(k, float(sc)) for k, sc in zip(pool, scores)]
        out = [c for c in out if c.similarity >= self.params.min_similarity]
        out.sort(key=lambda c: (-c.similarity, c.kf_id))
        return out if top_k is None else out[:top_k]

    def similarity(self, kf_a: int, kf_b: int) -> float:
        """Score between two indexed keyframes."""
        return self._vocab.similarity(self._encoded[kf_a], self._encoded[kf_b])

    def _train(self) -> None:
        p = self.params
        descs = [self._features[k].descriptors for k in self._ids]
        data = np.concatenate(descs) if descs else np.zeros((0, 32), np.uint8)
        if len(data) > p.max_train_descriptors:
            data = data[np.linspace(0, len(data) - 1, p.max_train_descriptors).astype(int)]
        tree = _train_tree(data, p.branching, p.depth, p.kmeans_iterations, p.min_word_descriptors,
                           np.random.default_rng(p.seed))
        words = [tree.words(d) for d in descs]
        n_docs = len(words)
        df = np.zeros(tree.n_words)
        for w in words:
            df[np.unique(w)] += 1
        idf = np.log1p(n_docs / np.maximum(df, 1))
        self._vocab = _Vocabulary(tree, idf, p.hamming_threshold, p.selectivity)
        self._trained_at = n_docs
        self._encoded = {k: self._vocab.encode(self._features[k].descriptors, w) for k, w in zip(self._ids, words)}


@dataclass
class _Tree:
    """Hierarchical k-majority tree; node 0 is the root, leaves carry word ids."""

    centers: list[np.ndarray]  # per node: (32,) uint8 packed 256-bit centre (root's unused)
    children: list[list[int]]
    word_of: list[int]  # per node: word id for leaves, -1 otherwise

    @property
    def n_words(self) -> int:
        return max(self.word_of) + 1

    @cached_property
    def _arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(children per node, -1 padded; centres as 4 uint64 each; word per node) of the finished tree."""
        kids = np.full((len(self.children), max(1, max(map(len, self.children)))), -1)
        for n, c in enumerate(self.children):
            kids[n, :len(c)] = c
        return kids, np.ascontiguousarray(np.stack(self.centers)).view(np.uint64), np.asarray(self.word_of)

    def words(self, descriptors: np.ndarray) -> np.ndarray:
        """Word id of each (N, 32) uint8 descriptor: down the tree to the nearest child centre at each
        level (ties: the first child), all descriptors a level at a time."""
        kids, centers, word_of = self._arrays
        d64 = np.ascontiguousarray(descriptors).view(np.uint64)
        node = np.zeros(len(descriptors), int)
        at = np.flatnonzero(kids[node, 0] >= 0)
        while len(at):
            options = kids[node[at]]  # (n, k), -1 past a node's children
            h = _bit_count(d64[at, None, :] ^ centers[np.maximum(options, 0)])
            h[options < 0] = np.iinfo(np.int64).max
            node[at] = options[np.arange(len(at)), np.argmin(h, axis=1)]
            at = at[kids[node[at], 0] >= 0]
        return word_of[node]


@dataclass
class _Encoded:
    """An image in vocabulary terms: descriptors sorted by word, and its self-similarity."""

    words: np.ndarray  # (N,) sorted word ids
    descriptors: np.ndarray  # (N, 32) in the same order
    self_score: float


KERNEL_CHUNK = 64  # images a query compares at once (bounds the pair arrays' memory on long runs)


@dataclass
class _Vocabulary:
    tree: _Tree
    idf: np.ndarray
    hamming_threshold: int
    selectivity: float

    @cached_property
    def _sigma(self) -> np.ndarray:
        """σ(h) for every Hamming distance h of 256-bit descriptors (0..256), in Python floats."""
        t, a = self.hamming_threshold, self.selectivity
        return np.array([(1.0 - h / t) ** a if h < t else 0.0 for h in range(257)])

    def encode(self, descriptors: np.ndarray, words: np.ndarray | None = None) -> _Encoded:
        w = self.tree.words(descriptors) if words is None else words
        order = np.argsort(w, kind="stable")
        e = _Encoded(w[order], descriptors[order], 0.0)
        e.self_score = self._kernels(e, [e])[0]
        return e

    def similarity(self, a: _Encoded, b: _Encoded) -> float:
        return float(self.similarities(a, [b])[0])

    def similarities(self, a: _Encoded, others: list[_Encoded]) -> np.ndarray:
        """The normalised score of ``a`` against each of ``others`` (0 where either has no self-similarity)."""
        out = np.zeros(len(others))
        if a.self_score <= 0:
            return out
        for start in range(0, len(others), KERNEL_CHUNK):
            chunk = others[start:start + KERNEL_CHUNK]
            for j, (b, k) in enumerate(zip(chunk, self._kernels(a, chunk))):
                if b.self_score > 0:
                    out[start + j] = k / float(np.sqrt(a.self_score * b.self_score))
        return out

    def _kernels(self, a: _Encoded, others: list[_Encoded]) -> list[float]:
        """Σ over same-word descriptor pairs of idf_w · σ(Hamming distance), for ``a`` against each of
        ``others`` at once: their words in one array keyed by (image, word), so one search finds every
        image's matches, in image order, then ``a``'s descriptor order, then the other's. Each image's
        terms are then summed on their own, as a comparison of the two alone would sum them."""
        n_words = int(self.idf.shape[0])
        keys = np.concatenate([j * n_words + b.words for j, b in enumerate(others)])
        descriptors = np.concatenate([b.descriptors for b in others]).view(np.uint64)  # (n, 4)
        wanted = (np.arange(len(others))[:, None] * n_words + a.words[None, :]).ravel()
        lo = np.searchsorted(keys, wanted, "left")
        count = np.searchsorted(keys, wanted, "right") - lo
        total = int(count.sum())
        ia = np.repeat(np.tile(np.arange(len(a.words)), len(others)), count)
        ib = np.repeat(lo, count) + np.arange(total) - np.repeat(np.cumsum(count) - count, count)
        # take: ~3x quicker than [] at gathering rows
        h = _bit_count(np.take(a.descriptors.view(np.uint64), ia, axis=0) ^ np.take(descriptors, ib, axis=0))
        terms = self._sigma[h] * self.idf[a.words[ia]]
        ends = np.cumsum(count.reshape(len(others), -1).sum(axis=1))
        return [float(terms[e - c:e].sum()) for e, c in zip(ends, np.diff(ends, prepend=0))]


def _bit_count(x: np.ndarray) -> np.ndarray:
    """Set bits of (..., 4) uint64 descriptor words, summed over the four a word at a time (int64): about 3x
    quicker than a reduction over a trailing axis of four."""
    h = np.bitwise_count(x[..., 0]).astype(np.int64)
    for w in range(1, 4):
        h += np.bitwise_count(x[..., w])
    return h


def _words64(bits: np.ndarray) -> np.ndarray:
    """(4, n) uint64: the n packed (n, 32) descriptors as four 64-bit words, word by word."""
    return np.ascontiguousarray(np.ascontiguousarray(bits).view(np.uint64).T)


def _hamming64(a64: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(n, m) Hamming distances between ``_words64`` descriptors and (m, 32) packed ones: each word's XOR a
    plain (n, m) array (quicker still than ``_bit_count`` of an (n, m, 4) one)."""
    b64 = np.ascontiguousarray(b).view(np.uint64)
    total = np.bitwise_count(a64[0][:, None] ^ b64[None, :, 0]).astype(np.int64)
    for w in range(1, 4):
        total += np.bitwise_count(a64[w][:, None] ^ b64[None, :, w])
    return total


def _kmajority(bits: np.ndarray, k: int, iterations: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """k-means on Hamming distance with bitwise-majority centres, k-means++ seeded.

    bits: (n, 32) packed descriptors; returns (k', 32) packed centres (k' <= k) and assignments.
    A centre's bit is set where at least half its members have it; the counts come from one product
    of the members' one-hot labels with their unpacked bits (float32 sums of 0/1 values below 2^24,
    hence exact in any summation order).
    """
    b64 = _words64(bits)
    first = int(rng.integers(len(bits)))
    centers = [bits[first]]
    d = _hamming64(b64, bits[first][None])[:, 0].astype(float)
    for _ in range(1, k):
        w = d**2
        if w.sum() == 0:
            break
        nxt = int(rng.choice(len(bits), p=w / w.sum()))
        centers.append(bits[nxt])
        d = np.minimum(d, _hamming64(b64, bits[nxt][None])[:, 0])
    C = np.stack(centers)
    assign = np.argmin(_hamming64(b64, C), axis=1)
    unpacked = np.unpackbits(bits, axis=1).astype(np.float32)
    labels = np.arange(len(C))
    for _ in range(iterations):
        onehot = (assign[None, :] == labels[:, None]).astype(np.float32)
        ones = onehot @ unpacked  # (k', 256): members with each bit set
        counts = np.bincount(assign, minlength=len(C))
        filled = counts > 0
        C[filled] = np.packbits(2 * ones[filled] >= counts[filled, None], axis=1)
        new = np.argmin(_hamming64(b64, C), axis=1)
        if np.array_equal(new, assign):
            break
        assign = new
    return C, assign


def _train_tree(
    descriptors: np.ndarray, k: int, depth: int, iterations: int, min_per_word: int, rng: np.random.Generator
) -> _Tree:
    bits = descriptors
    tree = _Tree(centers=[np.zeros(32, np.uint8)], children=[[]], word_of=[-1])

    def grow(node: int, members: np.ndarray, level: int) -> None:
        if level == depth or len(members) < max(k * min_per_word, k + 1):
            return
        C, assign = _kmajority(members, k, iterations, rng)
        for j in range(len(C)):
            child = len(tree.centers)
            tree.centers.append(C[j])
            tree.children.append([])
            tree.word_of.append(-1)
            tree.children[node].append(child)
            grow(child, members[assign == j], level + 1)

    grow(0, bits, 0)
    if not tree.children[0]:  # too few descriptors to split: one word, the kernel compares all pairs
        tree.word_of[0] = 0
        return tree
    leaf = 0
    for n in range(len(tree.centers)):
        if n and not tree.children[n]:
            tree.word_of[n] = leaf
            leaf += 1
    return tree
