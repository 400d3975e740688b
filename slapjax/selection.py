"""Which kitchens and takes a run uses: one reading of `config.data` for every part.

`data.kitchens` (comma-separated, "" = all), `data.exclude_kitchens` (held
out, e.g. for the fine-tuning study) and `data.takes` ("" = all; one take is
one demonstration) choose the examples that training reads, that evaluation
tests on and whose kitchens navigation drives in. Each of those asks this
module instead of splitting the strings itself.
"""

from __future__ import annotations

import dataclasses

import numpy as np


def split_csv(text) -> tuple[str, ...]:
    """ "a, b,,c" -> ("a", "b", "c")."""
    return tuple(s.strip() for s in str(text or "").split(",") if s.strip())


@dataclasses.dataclass(frozen=True)
class Selection:
    """Kitchens and takes; picklable, so grain workers get a copy of its predicate."""

    kitchens: tuple[str, ...] = ()  # () = every kitchen
    exclude_kitchens: tuple[str, ...] = ()
    takes: tuple[str, ...] = ()  # () = every take

    @classmethod
    def from_config(cls, config) -> Selection:
        data = config.get("data", {}) if hasattr(config, "get") else config.data
        return cls(
            split_csv(data.get("kitchens", "")),
            split_csv(data.get("exclude_kitchens", "")),
            split_csv(data.get("takes", "")),
        )

    @property
    def filters_examples(self) -> bool:
        return bool(self.exclude_kitchens or self.takes)

    def __call__(self, meta: dict) -> bool:
        """Whether one example (its `kitchen` and `take_name`) passes the exclusions."""
        if meta["kitchen"] in self.exclude_kitchens:
            return False
        return not self.takes or meta["take_name"] in self.takes

    def keeps_kitchen(self, kitchen: str) -> bool:
        keep = not self.kitchens or kitchen in self.kitchens
        return keep and kitchen not in self.exclude_kitchens

    def loader_args(self) -> dict:
        """The `kitchens` and `example_filter` arguments of `slapjax.input_pipeline`'s loaders."""
        return {
            "kitchens": list(self.kitchens) or None,
            "example_filter": self if self.filters_examples else None,
        }

    def rows(self, kitchen, take_name) -> np.ndarray:
        """[N] bool over records with these `kitchen` and `take_name` columns."""
        kitchen, take_name = np.asarray(kitchen), np.asarray(take_name)
        keep = np.ones(len(kitchen), bool)
        if self.kitchens:
            keep &= np.isin(kitchen, list(self.kitchens))
        if self.exclude_kitchens:
            keep &= ~np.isin(kitchen, list(self.exclude_kitchens))
        if self.takes:
            keep &= np.isin(take_name, list(self.takes))
        return keep

    def kitchens_of(self, table: dict) -> list[str]:
        """The selected kitchens of a task table (`tasks.json`), in its order."""
        return [k for k in table["kitchens"] if self.keeps_kitchen(k)]


def takes_of_kitchens(table: dict, kitchens, per_kitchen: int = 0) -> list[str]:
    """The first `per_kitchen` takes (0: all) of each kitchen of a task table, by name."""
    out = []
    for kitchen in kitchens:
        names = sorted(t["take_name"] for t in table["takes"] if t["kitchen"] == kitchen)
        if not names:
            raise ValueError(f"kitchen {kitchen!r} has no takes in the task table")
        out += names[:per_kitchen] if per_kitchen > 0 else names
    return out
