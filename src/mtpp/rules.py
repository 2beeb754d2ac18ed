"""The allowed values of a setting, stated once next to it (`Rule`, as dataclass field metadata via `setting`
or in a small table), and the one-line message every check of it raises; and configs as plain values.

`mtpp.config_checks` gathers the rules under their config paths; the constructors check through the same ones.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from numbers import Real

from omegaconf import DictConfig, ListConfig, OmegaConf

from mtpp.errors import ConfigError


@dataclass(frozen=True)
class Rule:
    """kind "int" or "float" with bounds low/high (None = open; inclusive unless low_open/high_open), or
    kind "choice" with its `choices` (a `False` among them is accepted but not listed: YAML `false`)."""

    kind: str
    low: float | None = None
    high: float | None = None
    low_open: bool = False
    high_open: bool = False
    choices: tuple = ()

    def span(self) -> str:
        """What the value must be, e.g. "an integer >= 1", "a number in (0, 180]", "one of ar, nar"."""
        if self.kind == "choice":
            return f"one of {', '.join(str(a) for a in self.choices if a is not False)}"
        word = "an integer" if self.kind == "int" else "a number"
        if self.high is None:
            return f"{word} {'>' if self.low_open else '>='} {self.low}"
        return f"{word} in {'(' if self.low_open else '['}{self.low}, {self.high}{')' if self.high_open else ']'}"

    def allows(self, value) -> bool:
        """Whether `value` is allowed (None always is: 'unset')."""
        if value is None:
            return True
        if self.kind == "choice":
            return value in self.choices
        number = isinstance(value, Real) and not isinstance(value, bool)  # numpy numbers too
        if not (number and math.isfinite(value) and (self.kind != "int" or float(value).is_integer())):
            return False
        if self.low is not None and not (value > self.low if self.low_open else value >= self.low):
            return False
        return self.high is None or (value < self.high if self.high_open else value <= self.high)

    def check(self, key: str, value, error: type[Exception] = ConfigError) -> None:
        """`error` "{key}={value!r}: must be {span}" when `value` is not allowed."""
        if not self.allows(value):
            raise error(f"{key}={value!r}: must be {self.span()}")


def integer(low: int, high: int | None = None) -> Rule:
    return Rule("int", low, high)


def number(low: float, high: float | None = None, *, low_open: bool = False, high_open: bool = False) -> Rule:
    return Rule("float", low, high, low_open, high_open)


def positive(high: float | None = None) -> Rule:
    """A number > 0 (and <= high)."""
    return Rule("float", 0, high, low_open=True)


def one_of(*choices) -> Rule:
    return Rule("choice", choices=tuple(choices))


def setting(default, rule: Rule):
    """A dataclass field with its rule as metadata (`rules_of` reads it)."""
    return field(default=default, metadata={"rule": rule})


def rules_of(cls) -> dict[str, Rule]:
    """field name -> Rule of a dataclass declared with `setting`."""
    return {f.name: f.metadata["rule"] for f in fields(cls) if "rule" in f.metadata}


def check_fields(obj, prefix: str, error: type[Exception] = ConfigError, skip: tuple[str, ...] = ()) -> None:
    """Every field rule of the dataclass instance `obj`, named `prefix` + field (`skip`: checked by the caller)."""
    for name, rule in rules_of(type(obj)).items():
        if name not in skip:
            rule.check(prefix + name, getattr(obj, name), error)


def check_table(table: Mapping[str, Rule], values: Mapping, prefix: str, error: type[Exception] = ConfigError):
    """Every rule of `table` (name -> Rule) against values[name], named `prefix` + name."""
    for name, rule in table.items():
        rule.check(prefix + name, values[name], error)


def plain(cfg):
    """A DictConfig or mapping as plain dicts, resolved (None stays None): a DictConfig left in the hparams
    breaks weights_only checkpoint loading."""
    if cfg is None or isinstance(cfg, (DictConfig, ListConfig)):
        return None if cfg is None else OmegaConf.to_container(cfg, resolve=True)
    return {k: plain(v) if isinstance(v, (Mapping, DictConfig)) else v for k, v in dict(cfg).items()}
