"""Windows of L consecutive frames, and the anchor-first frame order the model expects."""

from __future__ import annotations

from collections.abc import Sequence


def consecutive_windows(sequence_ids: Sequence, frame_numbers: Sequence[int], length: int) -> list[list[int]]:
    """Row positions of every window of `length` rows, centred on each row, that stays inside one sequence with
    frame numbers increasing by exactly 1; rows in time order."""
    half = length // 2
    windows = []
    for centre in range(half, len(frame_numbers) - (length - 1 - half)):
        rows = list(range(centre - half, centre - half + length))
        same_sequence = all(sequence_ids[r] == sequence_ids[rows[0]] for r in rows)
        consecutive = all(frame_numbers[b] - frame_numbers[a] == 1 for a, b in zip(rows, rows[1:]))
        if same_sequence and consecutive:
            windows.append(rows)
    return windows


def anchor_first(window: Sequence) -> list:
    """The centre frame first, then the others in time order: [f2, f0, f1, f3, f4] for five frames."""
    centre = len(window) // 2
    return [window[centre], *window[:centre], *window[centre + 1:]]
