"""How the shared preparation reports its progress: one callback, called as each stage moves.

The stages, in order, and what they count:
    world       synthetic world generation, in scenes
    cache       the prepared cache (frames loaded and resized), in frames
    texts       the scene-graph texts (both serialisations) of every frame, in frames
    embeddings  the text embeddings a target needs, in texts not embedded before

`on_progress(stage, done, total)` is called with done = 0 when a stage starts work and
then as it advances (done == total at its end); a stage that finds its output already made
is not reported. Callers that display or record progress (a terminal, a results database)
pass the callback down; the preparation knows nothing of them.
"""

from __future__ import annotations

from collections.abc import Callable

ProgressFn = Callable[[str, int, int], None]

STAGE_UNITS: dict[str, str] = {"world": "scenes", "cache": "frames", "texts": "frames", "embeddings": "texts"}


def report(on_progress: ProgressFn | None, stage: str, done: int, total: int) -> None:
    if on_progress is not None:
        on_progress(stage, done, total)
