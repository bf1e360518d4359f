"""Validation helpers shared by configs and makers: each error names the field, the value and what is valid."""

from __future__ import annotations

from collections.abc import Iterable


def check_choice(field: str, value, valid: Iterable) -> None:
    """Raise unless `value` is one of `valid`."""
    valid = list(valid)
    if value not in valid:
        raise ValueError(f"`{field}` must be one of {sorted(valid)}. Got {value!r}.")
