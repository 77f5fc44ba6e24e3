"""Immutable pytree dataclasses (the equinox/flax.struct idiom without the dependency).

Every field is a pytree leaf (traced, vmappable, differentiable) unless declared with
:func:`static_field`, in which case it is part of the tree structure: hashable, compared
by value, and passed to ``jax.jit`` as static configuration.
"""

from __future__ import annotations

import dataclasses
from typing import Any, TypeVar

import jax

T = TypeVar("T")


def static_field(**kwargs: Any) -> Any:
    """A dataclass field that is static (part of the treedef, not a leaf)."""
    return dataclasses.field(metadata={"static": True}, **kwargs)


def pytree_dataclass(cls: type[T]) -> type[T]:
    """Make ``cls`` a frozen dataclass registered as a JAX pytree, with ``.replace``."""
    cls = dataclasses.dataclass(frozen=True)(cls)
    fields = dataclasses.fields(cls)
    data = [f.name for f in fields if not f.metadata.get("static", False)]
    meta = [f.name for f in fields if f.metadata.get("static", False)]
    jax.tree_util.register_dataclass(cls, data_fields=data, meta_fields=meta)

    def replace(self: T, **changes: Any) -> T:
        """A copy with the given fields replaced (``dataclasses.replace``)."""
        unknown = set(changes) - {f.name for f in fields}
        if unknown:
            raise ValueError(
                f"{cls.__name__}.replace: unknown field(s) {sorted(unknown)}; "
                f"allowed: {[f.name for f in fields]}"
            )
        return dataclasses.replace(self, **changes)

    cls.replace = replace  # type: ignore[attr-defined]
    return cls
