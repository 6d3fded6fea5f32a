"""Single-agent mapping over a frame sequence (also the centralized oracle when given every frame)."""

from __future__ import annotations

from collections.abc import Callable, Sequence

from udon_mesh.data.frame import RGBDDataset
from udon_mesh.optim.mapper import Mapper

StepCallback = Callable[[int, int, dict[str, float]], None]  # (step, total_steps, stats)


def map_frames(
    mapper: Mapper,
    dataset: RGBDDataset,
    indices: Sequence[int],
    steps_per_frame: int,
    final_steps: int = 0,
    on_step: StepCallback | None = None,
) -> dict[str, float]:
    """Stream ``dataset[indices]`` into ``mapper``: ``steps_per_frame`` primal steps per arriving frame, then
    ``final_steps`` more over the keyframe buffer. Returns the last step's statistics."""
    total = len(indices) * steps_per_frame + final_steps
    stats: dict[str, float] = {}
    step = 0
    for i in indices:
        mapper.add_frame(dataset[i])
        for _ in range(steps_per_frame):
            stats = mapper.primal_step(None)
            step += 1
            if on_step is not None:
                on_step(step, total, stats)
    for _ in range(final_steps):
        stats = mapper.primal_step(None)
        step += 1
        if on_step is not None:
            on_step(step, total, stats)
    return stats
