"""Reference data and reference models: readers, synthetic corpus, p_conf, encoder, bundle."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from datafarm.reference.bundle import ReferenceModel


def __getattr__(name: str) -> Any:
    # Lazy, so that importing a light submodule (the readers) does not import torch.
    if name == "ReferenceModel":
        from datafarm.reference.bundle import ReferenceModel

        return ReferenceModel
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = ["ReferenceModel"]
