"""`Closing`: the one ``with`` protocol of every object that owns something to close."""

from __future__ import annotations

from typing import Self


class Closing:
    """Mixin: ``with obj:`` gives ``obj`` and calls ``obj.close()`` when the block ends, on every
    path (exceptions are not suppressed). Subclasses define an idempotent ``close()``."""

    def close(self) -> None:
        raise NotImplementedError

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
