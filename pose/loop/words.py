"""A flat vocabulary of binary words for place recognition: ORB descriptors clustered by
k-majority (each word the bitwise majority of its members), tf-idf word vectors of a
keyframe's words. Why words and how many: docs/experiments/loop-closure.md, "The retrieval
index"."""

from __future__ import annotations

import numpy as np


class Vocabulary:
    """A flat binary vocabulary: words (K, 32) uint8 and their idf weights."""

    def __init__(self, words: np.ndarray, idf: np.ndarray) -> None:
        import cv2

        self.words = np.ascontiguousarray(words, np.uint8)
        self.idf = np.asarray(idf, np.float32)
        self._bf = cv2.BFMatcher(cv2.NORM_HAMMING)

    def quantize(self, descriptors: np.ndarray) -> np.ndarray:
        if len(descriptors) == 0:
            return np.zeros(0, np.int32)
        return np.array([m.trainIdx for m in self._bf.match(descriptors, self.words)],
                        np.int32)

    def vector(self, words: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Sorted word ids and L2-normalised tf-idf weights of a keyframe's words."""
        ids, counts = np.unique(words, return_counts=True)
        w = counts.astype(np.float32) * self.idf[ids]
        n = float(np.linalg.norm(w))
        return ids.astype(np.int32), (w / n if n > 0 else w).astype(np.float32)

    @classmethod
    def train(cls, per_keyframe: list[np.ndarray], k: int, iterations: int,
              seed: int) -> Vocabulary:
        """k-majority clustering of the descriptors (each word the bitwise majority of its
        members), idf from the keyframes that contain each word."""
        import cv2

        X = np.ascontiguousarray(np.concatenate(per_keyframe), np.uint8)
        k = min(k, len(X))
        rng = np.random.default_rng(seed)
        C = X[rng.choice(len(X), size=k, replace=False)].copy()
        bits = np.unpackbits(X, axis=1)
        bf = cv2.BFMatcher(cv2.NORM_HAMMING)
        for _ in range(iterations):
            label = np.array([m.trainIdx for m in bf.match(X, C)], np.int64)
            order = np.argsort(label, kind="stable")
            ids, starts, counts = np.unique(label[order], return_index=True, return_counts=True)
            sums = np.add.reduceat(bits[order].astype(np.int32), starts, axis=0)
            # ties go to 0; a word that lost every member keeps its bits
            C[ids] = np.packbits((2 * sums > counts[:, None]).astype(np.uint8), axis=1)
        voc = cls(C, np.ones(k, np.float32))
        df = np.zeros(k, np.float64)
        for d in per_keyframe:
            df[np.unique(voc.quantize(d))] += 1
        voc.idf = np.log(len(per_keyframe) / np.maximum(df, 1.0)).astype(np.float32) + 1e-3
        return voc
