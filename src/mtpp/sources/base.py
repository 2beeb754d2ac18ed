"""What a data source is: the one small interface every adapter (nuScenes devkit, ScenarioNet, the synthetic
world) gives the rest of the pipeline, which sees nothing but `Scene` objects."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Protocol, runtime_checkable

from mtpp.data.scene import Scene


@runtime_checkable
class Source(Protocol):
    """A source is built from its Hydra config (`conf/data/<name>.yaml: source:`) and then only iterated.

    - The constructor checks what it can without reading every record (the folder and its tables exist, ...) and
      raises `mtpp.errors.DataError` naming the file or folder at fault.
    - `scenes()` yields every `Scene` in a fixed order, each with its lanes in the same world frame as its
      tracks. A record that cannot be read raises `DataError` naming the file and record; a record that is
      merely unusable for prediction (a track too short, an unknown category) is not an error.
    - Optionally, `__len__` gives the number of scenes `scenes()` yields (a progress total; `collections.abc
      .Sized`), and the class's static `input_files(**config)` returns `(base folder, files read)`, or None while
      they do not exist yet, so the cache can tell when its inputs changed.
    """

    def scenes(self) -> Iterator[Scene]: ...


__all__ = ["Source"]
