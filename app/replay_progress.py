"""A replay's progress bar: device time replayed of the span, samples per second (rich; silent when not a TTY)."""

from __future__ import annotations


class ProgressBar:
    """rich progress: device time replayed of the span, samples per second; silent when not a TTY."""

    def __init__(self, span_s: float, enabled: bool) -> None:
        self.progress = None
        if not enabled:
            return
        from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

        self.progress = Progress(TextColumn("replay"), BarColumn(), TextColumn("{task.fields[device]}"),
                                 TextColumn("{task.fields[rate]}"), TimeElapsedColumn(), transient=False)
        self.task = self.progress.add_task("replay", total=max(span_s, 1e-6), device="", rate="")
        self.progress.start()
        self.span_s = span_s

    def update(self, f: dict[str, str]) -> None:
        if self.progress is None:
            return
        device_s = float(f.get("device_s", 0))
        wall_s = max(float(f.get("wall_s", 0)), 1e-9)
        samples = int(f.get("samples", 0))
        self.progress.update(self.task, completed=min(device_s, self.span_s),
                             device=f"{device_s:7.2f} / {self.span_s:.2f} s device time",
                             rate=f"{samples / wall_s:6.0f} samples/s")

    def close(self) -> None:
        if self.progress is not None:
            self.progress.stop()
