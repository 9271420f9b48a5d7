"""Searching descriptor databases: one module per concept, used alike by `eval.py`, the place index and the
inference engine.

- `exact`: exhaustive squared-L2 top-k, streamed chunk by chunk (JAX or faiss) or resident on the devices;
- `sharded`: a database split over processes, each searching its own rows, the lists merged into the global top-k;
- `projection`: PCA (optionally whitened) fitted on a streamed sample, stored beside a model or an index;
- `approximate`: faiss IVF-Flat, IVF-PQ and HNSW indexes, saved with their parameters;
- `store`: descriptor files written as they are described;
- `recall`: Recall@k;
- `memory`: device placement of database rows and the resident search's memory check.

Ties go to the lower database index in every exact search, as a stable sort orders them.
"""

from unipr3d_jax.retrieval.exact import SEARCH_BACKENDS, brute_force_search, resident_search, search, search_backend
from unipr3d_jax.retrieval.recall import recall_at_k
from unipr3d_jax.retrieval.store import STORE_DTYPES, DescriptorStore, open_store

__all__ = ["SEARCH_BACKENDS", "STORE_DTYPES", "DescriptorStore", "open_store", "brute_force_search", "recall_at_k",
           "resident_search", "search", "search_backend"]
