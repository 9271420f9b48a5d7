"""Ground truth by distance: radius search, and the "lax" rule for sequences."""

from __future__ import annotations

import numpy as np


def radius_positives(db_xy, query_xy, radius: float) -> list[np.ndarray]:
    """For each query the sorted database indices within `radius` (inclusive), by planar Euclidean distance."""
    from scipy.spatial import cKDTree  # here: the input pipeline's worker processes import this module, not it

    db_xy, query_xy = np.asarray(db_xy, np.float64), np.asarray(query_xy, np.float64)
    if len(db_xy) == 0:
        return [np.zeros(0, np.int64) for _ in range(len(query_xy))]
    hits = cKDTree(db_xy).query_ball_point(query_xy, r=radius)
    return [np.asarray(sorted(h), np.int64) for h in hits]


def lax_sequence_positives(db_frames, query_frames, db_xy, query_xy, radius: float) -> list[np.ndarray]:
    """Database sequences positive for each query sequence: any of their frames within `radius` of any query
    frame. `db_frames` / `query_frames` are (sequences, L) indices into `db_xy` / `query_xy`."""
    db_frames, query_frames = np.asarray(db_frames), np.asarray(query_frames)
    near = radius_positives(db_xy, query_xy, radius)  # per query frame: nearby database frames
    sequences_of_frame: dict[int, list[int]] = {}
    for sequence, frames in enumerate(db_frames):
        for frame in set(frames.tolist()):
            sequences_of_frame.setdefault(frame, []).append(sequence)
    positives = []
    for frames in query_frames:
        nearby = set().union(*(near[f].tolist() for f in frames))
        sequences = {s for frame in nearby for s in sequences_of_frame.get(frame, ())}
        positives.append(np.asarray(sorted(sequences), np.int64))
    return positives
