"""Small helpers of the SB3 integration."""

from __future__ import annotations

import warnings
from collections.abc import Callable
from typing import Any

__all__ = ["deprecated_alias"]


def deprecated_alias(new: str, old: str) -> Callable[..., Any]:
    """A method ``old`` that emits a ``DeprecationWarning`` naming ``new`` and calls it.

    Examples:
        >>> import warnings
        >>> class Net:
        ...     def value_from_logits(self, logits):
        ...         return logits
        ...     q_values_from_logits = deprecated_alias("value_from_logits", "q_values_from_logits")
        >>> with warnings.catch_warnings(record=True) as caught:
        ...     warnings.simplefilter("always")
        ...     Net().q_values_from_logits(1)
        1
        >>> print(caught[0].message)
        Net.q_values_from_logits is deprecated; use Net.value_from_logits instead
    """

    def alias(self: Any, *args: Any, **kwargs: Any) -> Any:
        name = type(self).__name__
        warnings.warn(
            f"{name}.{old} is deprecated; use {name}.{new} instead",
            DeprecationWarning,
            stacklevel=2,
        )
        return getattr(self, new)(*args, **kwargs)

    alias.__name__ = alias.__qualname__ = old
    alias.__doc__ = f"Deprecated alias of :meth:`{new}`; emits a ``DeprecationWarning``."
    return alias
