"""Which panoramas and windows a query may be matched to: the pose prior and covisibility clustering."""

from __future__ import annotations

import numpy as np
from sklearn.cluster import DBSCAN

from app.geometry import headings_about_up_deg, map_up_direction
from app.types import Candidate, PosePrior


def panoramas_in_prior(positions: np.ndarray, prior: PosePrior | None) -> np.ndarray:
    """(M,) bool: panoramas whose projection position lies within the prior's radius (all when no prior)."""
    if prior is None:
        return np.ones(len(positions), bool)
    centre = np.asarray(prior.position, np.float64).reshape(3)
    return np.linalg.norm(positions - centre[None, :], axis=1) <= float(prior.radius_m)


def window_headings_deg(panorama_poses: np.ndarray, window_directions_local: np.ndarray) -> np.ndarray:
    """(M, n_windows) headings_about_up_deg of the (n_windows, 3) window centre directions (pano frame)."""
    directions_map = np.einsum("mij,wj->mwi", panorama_poses[:, :3, :3], window_directions_local)
    return headings_about_up_deg(directions_map, map_up_direction(panorama_poses))


def windows_in_prior(headings_deg: np.ndarray, prior: PosePrior | None) -> np.ndarray:
    """(M, n_windows) bool: windows whose centre heading is within the prior's heading tolerance."""
    if prior is None or prior.heading_deg is None:
        return np.ones(headings_deg.shape, bool)
    difference = np.mod(headings_deg - float(prior.heading_deg) + 180.0, 360.0) - 180.0
    return np.abs(difference) <= float(prior.heading_tolerance_deg)


def covisibility_clusters(
    positions: np.ndarray, similarities: np.ndarray, eps_m: float, min_weight: float
) -> np.ndarray:
    """DBSCAN labels (N,), -1 noise, weighted by similarity / max: the best candidate is never noise."""
    if len(positions) == 0:
        return np.zeros((0,), np.int64)
    top = float(np.max(similarities))
    weights = np.clip(similarities, 0.0, None) / top if top > 0 else np.ones(len(similarities))
    # DBSCAN's min_samples is an integer count of weights: scale the weights so that 1 means min_weight.
    clustering = DBSCAN(eps=eps_m, min_samples=1).fit(positions, sample_weight=weights / min_weight)
    return clustering.labels_.astype(np.int64)


def select_by_covisibility(
    ranked: list[Candidate], top_k_prime: int, eps_m: float, min_weight: float
) -> list[Candidate]:
    """The top-K' of the largest cluster (noise: clusters of one; ties: larger total similarity)."""
    if not ranked:
        return []
    positions = np.stack([np.asarray(c.position, np.float64) for c in ranked])
    scores = np.array([c.score for c in ranked], np.float64)
    labels = covisibility_clusters(positions, scores, eps_m, min_weight)
    noise = labels < 0
    labels = labels.copy()
    labels[noise] = labels.max(initial=-1) + 1 + np.arange(int(noise.sum()))  # singletons
    cluster_ids, sizes = np.unique(labels, return_counts=True)
    totals = np.array([scores[labels == cid].sum() for cid in cluster_ids])
    best = cluster_ids[np.lexsort((-totals, -sizes))[0]]
    members = np.flatnonzero(labels == best)
    members = members[np.argsort(-scores[members], kind="stable")]
    return [ranked[i] for i in members[:top_k_prime]]


def tracking_candidates(
    positions: np.ndarray, headings_deg: np.ndarray, prior: PosePrior, n_views: int
) -> list[Candidate]:
    """The n_views panoramas nearest a tracking prior (with heading) at the window facing it, nearest first;
    score 1 / (1 + distance m)."""
    if prior.heading_deg is None:
        raise ValueError("a tracking prior needs a heading (the guess's optical axis)")
    distance = np.linalg.norm(positions - np.asarray(prior.position, np.float64).reshape(1, 3), axis=1)
    nearest = [int(k) for k in np.argsort(distance, kind="stable")[:n_views] if distance[k] <= prior.radius_m]
    difference = np.abs(np.mod(headings_deg - float(prior.heading_deg) + 180.0, 360.0) - 180.0)
    return [
        Candidate(
            panorama_id=k,
            score=1.0 / (1.0 + float(distance[k])),
            position=positions[k].copy(),
            window=int(np.argmin(difference[k])),
        )
        for k in nearest
    ]
