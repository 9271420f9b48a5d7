"""How a database is searched, as one setting: exactly (streamed chunk by chunk with JAX or faiss, or resident on
the devices) or through an approximate index. `SearchSettings.searcher` gives the one search function that
`sharded.search_shards` runs over a process's rows, for evaluation and the place index alike."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path

from unipr3d_jax.retrieval import exact
from unipr3d_jax.retrieval.approximate import ApproximateIndex, IndexSettings

SEARCH_MODES = ("stream", "resident")


@dataclasses.dataclass(frozen=True)
class SearchSettings:
    """`mode`: "stream" reads the database chunk by chunk (`chunk_size` rows; any size) with `backend`
    (`exact.search_backend`), "resident" holds it split over this process's devices (it must fit their memory
    together; JAX only). `index`: exact search (kind "exact", the default and what published protocols use) or an
    approximate index built over the rows."""

    mode: str = "stream"
    backend: str = "auto"
    chunk_size: int = 65536
    index: IndexSettings = IndexSettings()

    def problems(self) -> list[str]:
        """What is wrong with the settings, each naming its key."""
        found = []
        if self.mode not in SEARCH_MODES:
            found.append(f"search_mode: must be one of {SEARCH_MODES}, got {self.mode!r}")
        if self.backend not in exact.SEARCH_BACKENDS:
            found.append(f"search_backend: must be one of {exact.SEARCH_BACKENDS}, got {self.backend!r}")
        if self.mode == "resident" and self.backend == "faiss":
            found.append("search_mode: 'resident' searches with JAX; the faiss backend streams (search_mode 'stream')")
        if isinstance(self.chunk_size, bool) or not isinstance(self.chunk_size, int) or self.chunk_size < 1:
            found.append(f"chunk_size: must be a positive integer, got {self.chunk_size!r}")
        found += [f"index.{problem}" for problem in self.index.problems()]
        if self.index.kind != "exact" and self.mode == "resident":
            found.append(f"index.kind: {self.index.kind!r} is searched by faiss; search_mode 'resident' is exact "
                         "search")
        return found

    def check(self) -> None:
        problems = self.problems()
        if problems:
            raise ValueError("; ".join(problems))

    def method(self) -> str:
        """What searches: "jax" or "faiss" (exact), or the approximate index's kind."""
        if self.index.kind != "exact":
            return self.index.kind
        return exact.search_backend(self.backend) if self.mode == "stream" else "jax"

    def searcher(self, index_path: Path | None = None) -> Callable:
        """search(queries, rows, k) -> (distances, positions in rows). An approximate index is built over the rows
        (and saved to `index_path` where given) before it is searched."""
        self.check()
        if self.index.kind != "exact":
            def approximate(queries, rows, k):
                index = ApproximateIndex.build(rows, self.index, self.chunk_size)
                if index_path is not None:
                    index.save(index_path)
                return index.search(queries, k)

            return approximate
        if self.mode == "resident":
            return exact.resident_search
        backend = exact.search_backend(self.backend)

        def streamed(queries, rows, k):
            return exact.search(queries, rows, k, self.chunk_size, backend=backend)

        return streamed
