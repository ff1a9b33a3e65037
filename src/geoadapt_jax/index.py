"""A streaming loop-closure index: add scans as they arrive, query for revisits, verify with the GCC.

    scan [n, 3|4] --bundle's preprocessing--> xyz [N, 3] + mask --model--> g [D], l [N, C]
    query: L2 on g over the stored scans (excluding those within `time_window` seconds)
      -> top_k candidates -> one jitted, fixed-size call: GCC beta, SGV score and the relative
         transform T_query_candidate (weighted Kabsch on the GCC's inliers) per candidate
      -> accepted loop closure if beta >= beta_threshold

Shapes are fixed everywhere a compilation happens: raw scans of any size are padded to the
preprocessing capacity on the host, the model always sees [1, N, 3], and the candidate list is
padded to `top_k` rows (padding rows are masked out of the result), so a stream of scans of
different sizes compiles each program once.

Storage is host memory in growable arrays (capacity doubles when full, so appends are amortised
O(1)). Per stored scan: D*4 (descriptor) + N*(3*4 + C*4 + 1) (xyz, local features, mask) + 8
(timestamp) bytes; `LoopClosureIndex.bytes_per_scan` gives the number for an index (the demo
model, N = 1024, C = 16, D = 256: 79,880 bytes, so about 80 MB per thousand scans).

Local features: "model" uses the bundle's local decoder (what the GCC was trained on);
"fpfh" uses FPFH histograms computed on the host (`registration.fpfh_features`), which need no
training and register well where the learned features are not yet good (e.g. a freshly
initialised or source-only model on a very different sensor). The accept/reject decision is
the GCC's beta and is only as good as the classifier: an untrained GCC gives beta near 0.5
for every pair, so train it on a labelled source first (the main job does).

`save(dir)` / `LoopClosureIndex.load(dir)` write and read the arrays (npz) plus a JSON that
refers to the bundle (by path when it has one; an in-memory bundle is saved inside dir).
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import shutil
from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from geoadapt_jax import gcc as gcc_lib
from geoadapt_jax.checkpoints import Bundle, load_bundle, save_bundle
from geoadapt_jax.data.preprocess import preprocess_scan
from geoadapt_jax.models import embed
from geoadapt_jax.registration import RegistrationConfig, correspondences, fit_transform, fpfh_features, refine_icp

__all__ = [
    "Candidate",
    "LoopClosure",
    "LoopClosureIndex",
    "verify_candidates",
    "write_g2o",
]

_FORMAT = "geoadapt_loop_closure_index/1"


class Candidate(NamedTuple):
    """One verified candidate of a query.

    id: stored scan id; timestamp: its time (s); l2: descriptor distance to the query;
    beta: GCC pair likelihood in (0, 1); sgv: spectral score e^T M e / K of the GCC's
    correspondences (SGV's score, with the GCC's d_thr); T_query_candidate: [4, 4] float64,
    x_query = T @ x_candidate; num_inliers: correspondences with non-zero inlier weight.
    """

    id: int
    timestamp: float
    l2: float
    beta: float
    sgv: float
    T_query_candidate: np.ndarray
    num_inliers: int


class LoopClosure(NamedTuple):
    """An accepted constraint between scan `query_id` (newer) and `candidate_id` (older).

    T_query_candidate: [4, 4] float64 relative pose (pose of the candidate in the query's frame).
    """

    query_id: int
    candidate_id: int
    query_timestamp: float
    candidate_timestamp: float
    T_query_candidate: np.ndarray
    beta: float
    sgv: float
    num_inliers: int
    l2: float


def _verify_one(qx, qf, qm, cx, cf, cm, gcc_cfg, reg_cfg):
    ca, cb, corr_mask, e, m = correspondences(qx, qf, qm, cx, cf, cm, gcc_cfg)
    profile = gcc_lib.inlier_profile(e, corr_mask, sort=gcc_cfg.sort, scale=gcc_cfg.scale)
    count = jnp.maximum(jnp.sum(corr_mask), 1).astype(jnp.float32)
    sgv = jnp.dot(e, m @ e) / count
    # x_query = T x_candidate: the candidate is cloud b of the registration.
    t, _, n_in = fit_transform(ca, cb, corr_mask, e, reg_cfg)
    return profile, sgv, t, n_in


@functools.partial(jax.jit, static_argnames=("gcc_cfg", "reg_cfg"))
def verify_candidates(gcc_params, q_xyz, q_feat, q_mask, c_xyz, c_feat, c_mask, c_valid=None, *, gcc_cfg, reg_cfg):
    """GCC verification and registration of one query against K candidates (one compilation
    per K, N, C and configs).

    Args:
      gcc_params: GCC parameters; gcc_cfg: GCCConfig; reg_cfg: RegistrationConfig (static).
      q_xyz: [N, 3] float32 metres; q_feat: [N, C] float32; q_mask: [N] bool (the query).
      c_xyz: [K, N, 3]; c_feat: [K, N, C]; c_mask: [K, N] (the candidates).
      c_valid: [K] bool or None: real candidates (padding slots are left out of the anchor
        context of GCCConfig.context="anchor"; their results are meaningless).

    Returns:
      beta [K] float32, sgv [K] float32, T [K, 4, 4] float32 (x_query = T x_candidate),
      num_inliers [K] int32.
    """
    one = functools.partial(_verify_one, q_xyz, q_feat, q_mask, gcc_cfg=gcc_cfg, reg_cfg=reg_cfg)
    profile, sgv, t, n_in = jax.vmap(one)(c_xyz, c_feat, c_mask)
    valid = None if c_valid is None else jnp.asarray(c_valid, bool)[None]
    beta = jax.nn.sigmoid(gcc_lib.candidate_logits(gcc_params, profile[None], sgv[None], gcc_cfg, valid))[0]
    return beta, sgv, t, n_in


class _Store:
    """Growable host arrays (capacity doubles when full)."""

    def __init__(self, n: int, c: int, d: int, capacity: int = 64):
        self.size = 0
        cap = max(1, int(capacity))
        self.desc = np.zeros((cap, d), np.float32)
        self.xyz = np.zeros((cap, n, 3), np.float32)
        self.feat = np.zeros((cap, n, c), np.float32)
        self.mask = np.zeros((cap, n), bool)
        self.timestamps = np.zeros((cap,), np.float64)

    @property
    def capacity(self) -> int:
        return self.desc.shape[0]

    def _grow(self, need: int):
        cap = self.capacity
        while cap < need:
            cap *= 2
        for name in ("desc", "xyz", "feat", "mask", "timestamps"):
            old = getattr(self, name)
            new = np.zeros((cap,) + old.shape[1:], old.dtype)
            new[: self.size] = old[: self.size]
            setattr(self, name, new)

    def append(self, desc, xyz, feat, mask, timestamps) -> np.ndarray:
        k = np.asarray(desc).shape[0]
        if self.size + k > self.capacity:
            self._grow(self.size + k)
        s = slice(self.size, self.size + k)
        self.desc[s], self.xyz[s], self.feat[s], self.mask[s], self.timestamps[s] = desc, xyz, feat, mask, timestamps
        ids = np.arange(self.size, self.size + k)
        self.size += k
        return ids


def _as_bundle(model) -> Bundle:
    if isinstance(model, Bundle):
        return model
    if isinstance(model, (tuple, list)) and len(model) == 5:
        params, model_cfg, pre_cfg, gcc_params, gcc_cfg = model
        return Bundle(model_cfg, pre_cfg, params, gcc_cfg, gcc_params, {})
    raise TypeError(
        "LoopClosureIndex: expected a checkpoints.Bundle or a tuple (params, model_cfg, preprocess_cfg, "
        f"gcc_params, gcc_cfg), got {type(model).__name__}"
    )


class LoopClosureIndex:
    """Streaming place-recognition index with GCC verification (see the module docstring).

    Args:
      model: a `checkpoints.Bundle`, or (params, model_cfg, preprocess_cfg, gcc_params, gcc_cfg).
        Without a GCC in the bundle pass `gcc=(GCCConfig, params)`.
      time_window: seconds; stored scans within this time of the query are never candidates
        (they are the same place because the robot has not moved far yet).
      top_k: candidates retrieved by L2 and verified per query (fixed: one compilation).
      beta_threshold: a candidate with beta >= threshold is an accepted loop closure.
      features: "model" (the bundle's local features) or "fpfh" (host FPFH, no training needed).
      fpfh_radius: metres (default 12 voxels of the preprocessing).
      gcc: optional (GCCConfig, params) replacing the bundle's classifier.
      registration: RegistrationConfig of the relative transforms.
      icp: refine accepted transforms with open3d point-to-point ICP on the padded clouds.
      icp_max_dist: metres (default 2 voxels, at least 0.5 m).
      seed: preprocessing of scan i uses fold_in(key(seed), i).
      initial_capacity: rows allocated before the first doubling.
    """

    def __init__(self, model, time_window: float = 30.0, top_k: int = 20, beta_threshold: float = 0.95, *,
                 features: str = "model", fpfh_radius: float | None = None, gcc=None,
                 registration: RegistrationConfig = RegistrationConfig(), icp: bool = False,
                 icp_max_dist: float | None = None, seed: int = 0, initial_capacity: int = 64):
        self.bundle = _as_bundle(model)
        if gcc is not None:
            self.gcc_cfg, self.gcc_params = gcc
        else:
            self.gcc_cfg, self.gcc_params = self.bundle.gcc_cfg, self.bundle.gcc_params
        if self.gcc_cfg is None or self.gcc_params is None:
            raise ValueError(
                "LoopClosureIndex: the bundle has no GCC (classifier) and none was given; train one on a "
                "labelled source (train.run_gcc_training) or pass gcc=(GCCConfig, params)"
            )
        if features not in ("model", "fpfh"):
            raise ValueError(f"LoopClosureIndex: features must be 'model' or 'fpfh', got {features!r}")
        if top_k < 1 or time_window < 0:
            raise ValueError(f"LoopClosureIndex: need top_k >= 1 and time_window >= 0, got {top_k}, {time_window}")
        self.time_window, self.top_k, self.beta_threshold = float(time_window), int(top_k), float(beta_threshold)
        self.features, self.registration, self.icp, self.seed = features, registration, bool(icp), int(seed)
        vox = self.bundle.preprocess_cfg.voxel_size or 0.25
        self.fpfh_radius = float(fpfh_radius) if fpfh_radius is not None else 12.0 * vox
        self.icp_max_dist = float(icp_max_dist) if icp_max_dist is not None else max(0.5, 2.0 * vox)
        mc = self.bundle.model_cfg
        c = mc.local_dim if features == "model" else 33
        self._store = _Store(mc.num_points, c, mc.global_dim, initial_capacity)
        self._closures: list[LoopClosure] = []
        self._key = jax.random.key(self.seed)

    # ------------------------------------------------------------------ properties
    def __len__(self) -> int:
        return self._store.size

    @property
    def bytes_per_scan(self) -> int:
        s = self._store
        return int(s.desc[0].nbytes + s.xyz[0].nbytes + s.feat[0].nbytes + s.mask[0].nbytes + 8)

    @property
    def timestamps(self) -> np.ndarray:
        return self._store.timestamps[: len(self)].copy()

    @property
    def descriptors(self) -> np.ndarray:
        return self._store.desc[: len(self)].copy()

    # ------------------------------------------------------------------ encoding
    def encode(self, scan, scan_id: int):
        """Preprocess and embed one raw scan -> (desc [D], xyz [N, 3], feat [N, C], mask [N])."""
        pts = np.asarray(scan, np.float32)
        if pts.ndim != 2 or pts.shape[1] not in (3, 4):
            raise ValueError(f"LoopClosureIndex: a scan must be [n, 3] or [n, 4] (x, y, z[, intensity]), got shape {pts.shape}")
        b = self.bundle
        xyz, mask = preprocess_scan(pts, b.preprocess_cfg, jax.random.fold_in(self._key, int(scan_id)))
        out = embed(b.params, b.model_cfg, xyz[None], mask[None], with_local=self.features == "model")
        xyz, mask = np.asarray(xyz), np.asarray(mask)
        if self.features == "model":
            feat = np.asarray(out["local"][0])
        else:
            feat = fpfh_features(xyz, mask, self.fpfh_radius)
        return np.asarray(out["global"][0]), xyz, feat, mask

    def _append(self, desc, xyz, feat, mask, timestamps) -> np.ndarray:
        """Store already-encoded rows ([k, D], [k, N, 3], [k, N, C], [k, N], [k]); returns ids."""
        return self._store.append(desc, xyz, feat, mask, np.asarray(timestamps, np.float64))

    def add(self, scan, timestamp: float) -> int:
        """Preprocess, embed and store one scan ([n, 3|4] float, sensor frame); returns its id."""
        enc = self.encode(scan, len(self))
        return int(self._append(*(x[None] for x in enc), [float(timestamp)])[0])

    # ------------------------------------------------------------------ querying
    def _retrieve(self, desc, timestamp, k):
        s = self._store
        n = s.size
        if n == 0:
            return np.zeros(0, np.int64), np.zeros(0, np.float32)
        diff = s.desc[:n] - desc[None, :]
        d = np.sqrt(np.einsum("ij,ij->i", diff, diff))
        if timestamp is not None:
            d = np.where(np.abs(s.timestamps[:n] - float(timestamp)) < self.time_window, np.inf, d)
        eligible = int(np.isfinite(d).sum())
        k = min(k, eligible)
        if k == 0:
            return np.zeros(0, np.int64), np.zeros(0, np.float32)
        part = np.argpartition(d, k - 1)[:k] if k < n else np.arange(n)
        part = part[np.isfinite(d[part])]
        order = part[np.lexsort((part, d[part]))]
        return order.astype(np.int64), d[order].astype(np.float32)

    def _query_encoded(self, desc, xyz, feat, mask, timestamp, k) -> list[Candidate]:
        ids, l2 = self._retrieve(desc, timestamp, k)
        if ids.size == 0:
            return []
        s = self._store
        rows = np.concatenate([ids, np.full(self.top_k - ids.size, ids[0])]) if ids.size < self.top_k else ids[: self.top_k]
        beta, sgv, t, n_in = verify_candidates(
            self.gcc_params, xyz, feat, mask, s.xyz[rows], s.feat[rows], s.mask[rows],
            np.arange(rows.size) < ids.size, gcc_cfg=self.gcc_cfg, reg_cfg=self.registration,
        )
        beta, sgv, t, n_in = (np.asarray(x) for x in (beta, sgv, t, n_in))
        out = []
        for j, cid in enumerate(ids):
            tj = t[j].astype(np.float64)
            if self.icp and beta[j] >= self.beta_threshold:
                tj = refine_icp(tj, xyz, mask, s.xyz[cid], s.mask[cid], self.icp_max_dist)
            out.append(Candidate(int(cid), float(s.timestamps[cid]), float(l2[j]), float(beta[j]), float(sgv[j]), tj, int(n_in[j])))
        out.sort(key=lambda c: (-c.beta, -c.sgv, c.l2))
        return out

    def query(self, scan, k: int | None = None, timestamp: float | None = None) -> list[Candidate]:
        """Candidates of a scan among the stored ones, verified; sorted by beta, then SGV.

        Args:
          scan: [n, 3|4] raw points (sensor frame).
          k: candidates to return, at most top_k (default top_k); verification always runs on a
            top_k-sized (padded) batch.
          timestamp: seconds; stored scans within time_window of it are left out (None: none).
        """
        k = self.top_k if k is None else int(k)
        if not 1 <= k <= self.top_k:
            raise ValueError(f"query: k must lie in [1, top_k={self.top_k}], got {k}")
        desc, xyz, feat, mask = self.encode(scan, len(self))
        return self._query_encoded(desc, xyz, feat, mask, timestamp, k)

    def add_and_query(self, scan, timestamp: float) -> tuple[int, list[Candidate]]:
        """The live loop: query the stored scans with this one, then store it (encoded once).

        Returns (new id, candidates); candidates with beta >= beta_threshold are recorded as
        loop closures (see `loop_closures`).
        """
        enc = self.encode(scan, len(self))
        cands = self._query_encoded(*enc, float(timestamp), self.top_k)
        new_id = int(self._append(*(x[None] for x in enc), [float(timestamp)])[0])
        for c in cands:
            if c.beta >= self.beta_threshold:
                self._closures.append(LoopClosure(new_id, c.id, float(timestamp), c.timestamp, c.T_query_candidate,
                                                  c.beta, c.sgv, c.num_inliers, c.l2))
        return new_id, cands

    def loop_closures(self, min_beta: float | None = None, best_only: bool = True) -> list[LoopClosure]:
        """Accepted constraints recorded by `add_and_query`.

        Args:
          min_beta: a stricter threshold than beta_threshold (None: beta_threshold).
          best_only: keep only the highest-beta closure of each query scan.
        """
        thr = self.beta_threshold if min_beta is None else max(float(min_beta), self.beta_threshold)
        kept = [c for c in self._closures if c.beta >= thr]
        if best_only:
            best: dict[int, LoopClosure] = {}
            for c in kept:
                if c.query_id not in best or c.beta > best[c.query_id].beta:
                    best[c.query_id] = c
            kept = sorted(best.values(), key=lambda c: c.query_id)
        return kept

    # ------------------------------------------------------------------ persistence
    def _settings(self) -> dict:
        return {"time_window": self.time_window, "top_k": self.top_k, "beta_threshold": self.beta_threshold,
                "features": self.features, "fpfh_radius": self.fpfh_radius, "registration": dataclasses.asdict(self.registration),
                "icp": self.icp, "icp_max_dist": self.icp_max_dist, "seed": self.seed}

    def save(self, directory) -> str:
        """Write the index to `directory` atomically (a sibling temp folder renamed into place).

        Contents: arrays.npz (descriptors, clouds, features, masks, timestamps, closures),
        index.json (settings, GCC, bundle reference); bundle/ when the bundle has no path.
        """
        directory = os.path.abspath(os.fspath(directory))
        parent = os.path.dirname(directory)
        os.makedirs(parent, exist_ok=True)
        tmp = f"{directory}.tmp.{os.getpid()}"
        shutil.rmtree(tmp, ignore_errors=True)
        os.makedirs(tmp)
        try:
            s, n = self._store, len(self)
            cl = self._closures
            np.savez(os.path.join(tmp, "arrays.npz"), desc=s.desc[:n], xyz=s.xyz[:n], feat=s.feat[:n], mask=s.mask[:n],
                     timestamps=s.timestamps[:n],
                     closure_ids=np.array([[c.query_id, c.candidate_id] for c in cl], np.int64).reshape(-1, 2),
                     closure_times=np.array([[c.query_timestamp, c.candidate_timestamp] for c in cl], np.float64).reshape(-1, 2),
                     closure_T=np.array([c.T_query_candidate for c in cl], np.float64).reshape(-1, 4, 4),
                     closure_scores=np.array([[c.beta, c.sgv, c.num_inliers, c.l2] for c in cl], np.float64).reshape(-1, 4))
            bundle_ref = self.bundle.path
            if bundle_ref is None:
                save_bundle(os.path.join(tmp, "bundle"), self.bundle.model_cfg, self.bundle.preprocess_cfg, self.bundle.params,
                            self.bundle.gcc_cfg, self.bundle.gcc_params, meta={"saved_with": "LoopClosureIndex"})
                bundle_ref = "bundle"
            gcc_own = self.gcc_params is not self.bundle.gcc_params
            if gcc_own:
                np.savez(os.path.join(tmp, "gcc_params.npz"),
                         **{"/".join(str(getattr(k, "key", k)) for k in path): np.asarray(v)
                            for path, v in jax.tree_util.tree_flatten_with_path(self.gcc_params)[0]})
            info = {"format": _FORMAT, "size": n, "bundle": bundle_ref, "settings": self._settings(),
                    "gcc": dataclasses.asdict(self.gcc_cfg) if gcc_own else None}
            with open(os.path.join(tmp, "index.json"), "w", encoding="utf-8") as f:
                json.dump(info, f, indent=2)
            old = None
            if os.path.exists(directory):
                old = f"{directory}.old.{os.getpid()}"
                os.replace(directory, old)
            os.replace(tmp, directory)
            if old:
                shutil.rmtree(old, ignore_errors=True)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        return directory

    @classmethod
    def load(cls, directory, bundle: Bundle | None = None) -> "LoopClosureIndex":
        """Read an index written by `save` (its bundle from the stored reference unless given)."""
        directory = os.path.abspath(os.fspath(directory))
        path = os.path.join(directory, "index.json")
        if not os.path.isfile(path):
            raise FileNotFoundError(f"{directory}: no index.json; not a folder written by LoopClosureIndex.save")
        with open(path, encoding="utf-8") as f:
            info = json.load(f)
        if info.get("format") != _FORMAT:
            raise ValueError(f"{path}: format {info.get('format')!r}, expected {_FORMAT!r}")
        if bundle is None:
            ref = info["bundle"]
            bundle = load_bundle(ref if os.path.isabs(ref) else os.path.join(directory, ref))
        st = dict(info["settings"])
        st["registration"] = RegistrationConfig(**st["registration"])
        gcc = None
        if info.get("gcc") is not None:
            g = dict(info["gcc"])
            g["hidden"] = tuple(g["hidden"])
            with np.load(os.path.join(directory, "gcc_params.npz")) as z:
                params: dict = {}
                for name in z.files:
                    layer, leaf = name.split("/")
                    params.setdefault(layer, {})[leaf] = jnp.asarray(z[name])
            gcc = (gcc_lib.GCCConfig(**g), params)
        idx = cls(bundle, gcc=gcc, **st)
        with np.load(os.path.join(directory, "arrays.npz")) as z:
            if z["feat"].shape[2:] != idx._store.feat.shape[2:] or z["xyz"].shape[1:2] != idx._store.xyz.shape[1:2]:
                raise ValueError(f"{directory}: stored arrays ({z['xyz'].shape}, {z['feat'].shape}) do not fit the bundle "
                                 f"(N={bundle.model_cfg.num_points}, features {idx.features})")
            idx._append(z["desc"], z["xyz"], z["feat"], z["mask"], z["timestamps"])
            for (q, c), (tq, tc), t, (b, sg, ni, l2) in zip(z["closure_ids"], z["closure_times"], z["closure_T"], z["closure_scores"]):
                idx._closures.append(LoopClosure(int(q), int(c), float(tq), float(tc), t, float(b), float(sg), int(ni), float(l2)))
        return idx


def write_g2o(path, closures: Sequence[LoopClosure], sigma_t: float = 0.2, sigma_r_deg: float = 2.0) -> int:
    """Write loop closures as g2o edges, one line each (atomically); returns the number written.

    Line: ``EDGE_SE3:QUAT id_a id_b x y z qx qy qz qw`` + the 21 upper-triangle entries of the
    6x6 information matrix (order x, y, z, roll, pitch, yaw), with id_a = the query (newer)
    scan, id_b = the candidate, and the measurement = pose of b in a's frame
    (T_query_candidate), the g2o convention for an edge a -> b. The information is diagonal,
    1/sigma_t^2 on translation (metres) and 1/sigma_r^2 on rotation (radians).
    """
    from scipy.spatial.transform import Rotation

    info = np.diag([1.0 / sigma_t ** 2] * 3 + [1.0 / np.deg2rad(sigma_r_deg) ** 2] * 3)
    upper = info[np.triu_indices(6)]
    lines = []
    for c in closures:
        t = np.asarray(c.T_query_candidate, np.float64)
        q = Rotation.from_matrix(t[:3, :3]).as_quat()  # x, y, z, w
        vals = list(t[:3, 3]) + list(q) + list(upper)
        lines.append(f"EDGE_SE3:QUAT {int(c.query_id)} {int(c.candidate_id)} " + " ".join(f"{v:.9g}" for v in vals))
    path = os.fspath(path)
    tmp = f"{path}.tmp.{os.getpid()}"
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(tmp, "w", encoding="utf-8") as f:
        f.write("".join(ln + "\n" for ln in lines))
    os.replace(tmp, path)
    return len(lines)
