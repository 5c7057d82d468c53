"""Place retrieval: whitened keyframe descriptors in a FAISS inner-product
index, scored by single and sequence similarity."""

from __future__ import annotations

import numpy as np

from .config import LoopConfig


class PlaceIndex:
    """Whitened keyframe descriptors in a FAISS inner-product index."""

    def __init__(self, cfg: LoopConfig):
        import faiss

        self.cfg, self._faiss = cfg, faiss
        self.raw: list[np.ndarray] = []  # kept until the whitening is frozen
        self._white = np.empty((0, 0), np.float32)  # capacity doubles; rows [:n] are used
        self.index = None
        self.mu = self.P = None
        self.n = 0
        self.frozen = False
        self.fits = 0

    def _whiten(self, X: np.ndarray) -> np.ndarray:
        Y = (X - self.mu) @ self.P
        return (Y / np.maximum(np.linalg.norm(Y, axis=1, keepdims=True), 1e-12)).astype(np.float32)

    def _fit(self) -> None:
        X = np.stack(self.raw).astype(np.float64)
        self.mu = X.mean(0)
        C = np.cov((X - self.mu).T)
        w, U = np.linalg.eigh(C)
        w, U = w[::-1], U[:, ::-1]
        d = int(min(self.cfg.max_dim, X.shape[1], max(8, len(X) // 2)))
        reg = 1e-2 * w[:d].mean()
        self.P = U[:, :d] / np.sqrt(w[:d] + reg)
        W = self._whiten(X)
        self._white = np.empty((max(2 * len(W), 64), d), np.float32)
        self._white[: len(W)] = W
        self.index = self._faiss.IndexFlatIP(d)
        self.index.add(W)
        self.fits += 1
        if len(X) >= self.cfg.whiten_cap:
            self.frozen, self.raw = True, []

    def add(self, desc: np.ndarray) -> int:
        """-> the keyframe's id (0, 1, ...)."""
        desc = np.asarray(desc, np.float64).reshape(-1)
        kid = self.n
        self.n += 1
        if not self.frozen:
            self.raw.append(desc)
        n_fit = self.cfg.whiten_after * 2**self.fits
        if not self.frozen and self.n >= min(n_fit, self.cfg.whiten_cap):
            self._fit()
        elif self.index is not None:
            w = self._whiten(desc[None])
            if kid >= len(self._white):
                grown = np.empty((2 * len(self._white), self._white.shape[1]), np.float32)
                grown[:kid] = self._white[:kid]
                self._white = grown
            self._white[kid] = w[0]
            self.index.add(w)
        return kid

    @property
    def white(self) -> np.ndarray:
        """Whitened, normalised descriptors of the keyframes added so far."""
        return self._white[: self.n] if self.index is not None else self._white[:0]

    @property
    def ready(self) -> bool:
        return self.index is not None

    def seq_score(self, i: int, j: int) -> float:
        L = min(self.cfg.seq_len, j + 1, i + 1)
        a, b = self.white[i - L + 1 : i + 1], self.white[j - L + 1 : j + 1]
        return float((a * b).sum(1).mean())

    def score(self, i: int, j: int) -> tuple[float, float, float]:
        """-> (score, sequence score, single score) of keyframes (i, j)."""
        single = float(self.white[i] @ self.white[j])
        seq = self.seq_score(i, j)
        return 0.5 * (single + seq), seq, single

    def query(self, i: int, last_allowed: int) -> list[tuple[int, float, float, float]]:
        """The ``top_k`` nearest keyframes to ``i`` among ids ``<= last_allowed``:
        ``(j, score, sequence score, single score)``, best score first."""
        if not self.ready or last_allowed < 0:
            return []
        faiss = self._faiss
        k = min(self.cfg.top_k, last_allowed + 1)
        params = faiss.SearchParameters(sel=faiss.IDSelectorRange(0, last_allowed + 1))
        _, idx = self.index.search(self.white[i : i + 1], k, params=params)
        out = [(int(j), *self.score(i, int(j))) for j in idx[0] if j >= 0]
        return sorted(out, key=lambda c: -c[1])

    def nbytes(self) -> int:
        return self._white.nbytes + sum(r.nbytes for r in self.raw)
