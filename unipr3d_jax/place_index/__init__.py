"""Place search over your own images or videos.

    python -m unipr3d_jax.place_index build --images street/ --checkpoint converted/unipr3d --index my_index
    python -m unipr3d_jax.place_index query --index my_index --images new_photos/ --visualize out/

An index holds the descriptors of its items (single images, or sliding windows of `--sequence-length` frames over an
ordered folder or video, anchor frame first), the item paths, optional positions, and the identity of the model
that made it; adding images to an index appends, and an index made by another model is refused. Its first build can
make the descriptors compact (`--projection FILE`, or `--projection-dim N` fitted on the first build's images) and
give it an approximate index (`--index-kind ivf_flat|ivf_pq|hnsw`, rebuilt over every item on each build); both
stay with the index (docs/evaluation.md says what each costs in recall).

With `--num-processes N --process-id I --coordinator-address HOST:PORT` (one command per process, as for eval.py,
over one index folder that every process sees) each process keeps the descriptors its devices described as its own
part of the index and searches them, and the per-process lists are merged (`retrieval.sharded`). An index built by
N processes is appended to by N and queried by N or by one.

The modules: `frames` (images and video frames into items), `positions`, `storage` (the index's files on disk),
`descriptors` (the model's identity and its descriptors of items), `pending` (a build's unfinished work and its
commit), `build`, `query` and `command` (the command line).
"""

from unipr3d_jax.place_index.command import main

__all__ = ["main"]
