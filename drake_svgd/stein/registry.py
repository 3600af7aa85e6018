"""Named parts: build a formulation, step rule, ... from its name and keyword parameters."""
from __future__ import annotations

from typing import Any, Mapping

__all__ = ["build_named"]


def build_named(registry: Mapping[str, type], name_or_object: Any, parameters: Mapping,
                option: str):
    """``registry[name](**parameters)``, or the object itself when it is not a name.

    Errors name the option and list the known names.
    """
    if not isinstance(name_or_object, str):
        if parameters:
            raise ValueError(f"parameters given with a `{option}` object; configure the "
                             "object instead")
        return name_or_object
    try:
        cls = registry[name_or_object]
    except KeyError:
        raise ValueError(f"unknown `{option}` {name_or_object!r}; expected one of "
                         f"{tuple(registry)}") from None
    try:
        return cls(**parameters)
    except TypeError as err:
        raise ValueError(f"bad parameters for `{option}` {name_or_object!r}: {err}") from None
