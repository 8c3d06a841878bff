"""The progress bar every long `recon` command shows on stderr (tqdm: percent, elapsed, ETA)."""
from __future__ import annotations

import sys

__all__ = ["ProgressBar"]


class ProgressBar:
    """Overall progress over a sequence of `stages`, fed with progress(stage, fraction of that
    stage) (the library's callbacks); the label is the stage running. Disabled: does nothing."""

    def __init__(self, stages, stream=None, *, enabled: bool = True):
        self.stages = tuple(stages)
        self.bar = None
        if enabled:
            from tqdm import tqdm

            # sys.stderr looked up now, not at import (a default argument would keep a stale stream).
            self.bar = tqdm(total=100, file=sys.stderr if stream is None else stream, unit="%", ncols=80,
                            bar_format="{l_bar}{bar}| {n:.0f}% [{elapsed}<{remaining}]", leave=True,
                            mininterval=0, miniters=1)  # every stage is drawn, however short

    def __call__(self, stage: str, fraction: float) -> None:
        if self.bar is None:
            return
        i = self.stages.index(stage) if stage in self.stages else 0
        overall = 100.0 * (i + min(max(fraction, 0.0), 1.0)) / len(self.stages)
        if overall > self.bar.n:
            self.bar.set_description_str(f"{stage:<14s}", refresh=False)
            self.bar.update(overall - self.bar.n)

    def stage(self, name: str):
        """progress(fraction) for one stage (the library's single-stage callbacks)."""
        return lambda fraction: self(name, fraction)

    def close(self):
        if self.bar is not None:
            self.bar.close()
