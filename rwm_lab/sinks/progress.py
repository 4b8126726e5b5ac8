"""A progress bar as a sink (tqdm): one tick per agent step."""

from __future__ import annotations

from typing import Self

from tqdm import tqdm


class ProgressBar:
    """`with ProgressBar(steps, "walker-step rwm") as bar: run(session, steps, [bar])`."""

    def __init__(
        self, total: int, desc: str | None = None, disable: bool = False, mininterval: float = 0.5
    ):
        self.bar = tqdm(
            total=total, desc=desc, unit="step", disable=disable, mininterval=mininterval
        )

    def __call__(self, record) -> None:
        self.bar.update(1)

    def close(self) -> None:
        self.bar.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
