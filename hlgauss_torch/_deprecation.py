"""Old spellings that keep working for one release, with a ``DeprecationWarning`` naming the new.

:func:`legacy_arguments` wraps a constructor or function whose arguments became keyword-only or
were renamed; :class:`Alias` is an attribute kept under its old name. The new names are the
only ones documented; the old ones warn at every use, pointing at the caller's line.
"""

from __future__ import annotations

import functools
import warnings
from collections.abc import Callable, Mapping
from typing import Any, TypeVar, cast

_F = TypeVar("_F", bound=Callable[..., Any])

_ORDINALS = {4: "4th", 5: "5th", 6: "6th"}


def warn(old: str, new: str, stacklevel: int = 3) -> None:
    """Warns that ``old`` is deprecated in favour of ``new``.

    ``stacklevel`` 3 points at the caller's caller: the user's line when called from a
    deprecated method or wrapper. Silent while ``torch.compile`` traces (the warning is
    given by eager calls), so that an old spelling in compiled code still compiles with
    ``fullgraph=True``.
    """
    import torch

    if torch.compiler.is_compiling():
        return
    warnings.warn(
        f"{old} is deprecated and will be removed in the next release; use {new} instead",
        DeprecationWarning,
        stacklevel=stacklevel,
    )


def legacy_arguments(
    *,
    positional: int | None = None,
    legacy: tuple[str, ...] = (),
    renamed: Mapping[str, str] | None = None,
    refuse_strings: Mapping[str, str] | None = None,
) -> Callable[[_F], _F]:
    """Accepts, with a warning, the positional arguments and keyword names a signature lost.

    Args:
        positional: Positional arguments the new signature takes (``self`` included for a
            method); ``None`` leaves positional arguments alone.
        legacy: The keyword-only arguments that used to follow them positionally, in their
            old order; each is passed on by keyword, with a warning naming it.
        renamed: ``{old: new}`` keyword names; ``old=`` is passed on as ``new=``.
        refuse_strings: ``{name: keyword}`` for legacy positions where a string cannot be
            meant (e.g. a reduction given where ``sigma`` used to sit): a ``TypeError`` names
            ``keyword=`` instead of a warning.
    """
    renames = dict(renamed or {})
    refuse = dict(refuse_strings or {})

    def decorate(fn: _F) -> _F:
        name = fn.__qualname__.removesuffix(".__init__")

        @functools.wraps(fn)
        def wrapper(*args: Any, **kwargs: Any) -> Any:
            if positional is not None and len(args) > positional:
                extra = args[positional:]
                if len(extra) > len(legacy):
                    raise TypeError(
                        f"{name}() takes at most {positional + len(legacy)} positional "
                        f"arguments ({len(args)} given)"
                    )
                for index, (key, value) in enumerate(zip(legacy, extra, strict=False)):
                    if key in kwargs:
                        raise TypeError(f"{name}() got multiple values for argument {key!r}")
                    if key in refuse and isinstance(value, str):
                        place = _ORDINALS.get(positional + index, f"#{positional + index}")
                        raise TypeError(
                            f"{name}() got the string {value!r} as its {place} positional "
                            f"argument, which is {key}; pass {refuse[key]}={value!r} by keyword "
                            "(arguments after num_bins are keyword-only)"
                        )
                    kwargs[key] = value
                keys = legacy[: len(extra)]
                warn(
                    f"passing {', '.join(keys)} to {name}() positionally",
                    ", ".join(f"{key}={kwargs[key]!r}" for key in keys),
                )
                args = args[:positional]
            for old, new in renames.items():
                if old in kwargs:
                    if new in kwargs:
                        raise TypeError(f"{name}() got both {old}= and {new}=; pass only {new}=")
                    warn(f"{name}({old}=...)", f"{new}=")
                    kwargs[new] = kwargs.pop(old)
            return fn(*args, **kwargs)

        return cast(_F, wrapper)

    return decorate


class Alias:
    """A deprecated attribute that reads and writes the attribute ``new``, with a warning."""

    def __init__(self, new: str) -> None:
        self.new = new
        self.old = ""

    def __set_name__(self, owner: type, name: str) -> None:
        self.old = name

    def __get__(self, obj: Any, owner: type | None = None) -> Any:
        if obj is None:
            return self
        warn(f"{type(obj).__name__}.{self.old}", f".{self.new}")
        return getattr(obj, self.new)

    def __set__(self, obj: Any, value: Any) -> None:
        warn(f"{type(obj).__name__}.{self.old}", f".{self.new}")
        setattr(obj, self.new, value)
