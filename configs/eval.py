"""Evaluation settings: `python eval.py --config configs/eval.py:msls_val,nordland --config.checkpoint=...`.

The part after the colon lists the datasets (names in unipr3d_jax.data.registry.DATASETS).
"""

import dataclasses

from ml_collections import config_dict

from unipr3d_jax.compile_cache import default_folder
from unipr3d_jax.data.pipelines import DEFAULT_READ_AHEAD
from unipr3d_jax.retrieval.approximate import IndexSettings
from unipr3d_jax.retrieval.projection import ProjectionSettings
from unipr3d_jax.sharding import DISTRIBUTED_DEFAULTS


def get_config(datasets: str = "msls_val"):
    config = config_dict.ConfigDict()
    config.datasets = datasets
    config.checkpoint = ""  # converted directory, or a reference .ckpt / .pt / .safetensors
    config.compute_dtype = ""  # "" : bfloat16 on GPUs and TPUs, float32 on CPU; or "float32" / "bfloat16"
    # "": the platform's (unipr3d_jax.attention.default_implementation); or "xla", "cudnn", "blockwise", "splash"
    config.attention_implementation = ""
    config.stored_lora = "apply"  # what the reference evaluation computes (docs/checkpoints.md: the stored-LoRA trap)
    config.data_root = ""  # parent of the dataset folders (msls/, pittsburgh/, nordland/, ...)
    # datasets=folders: your own "@"-format folders (UTM in the file names), positives within positive_radius metres
    config.database_folder = ""
    config.queries_folder = ""
    config.positive_radius = 25.0
    config.workdir = "runs/eval"
    # Each pass's descriptors are stored in the workdir as they come, with a record of the finished batches: run
    # the same command again and a killed evaluation continues where it stopped (other settings are refused,
    # naming them). False describes everything again.
    config.resume = True
    # Compiled programs are kept here (in a folder per processor) for the next run; "" compiles every time.
    config.compile_cache = default_folder()
    config.descriptors = ""  # an .npz with `database` and `queries`: score them without a model or images
    config.image_size = (392, 518)
    config.batch_size = 8
    config.workers = 0  # decoding processes; 0 uses grain's read-ahead threads only
    config.read_ahead = DEFAULT_READ_AHEAD  # batches read ahead of the devices (per worker process, +4 in its lane)
    config.stall_timeout = 600  # seconds without a batch of images before the run stops naming why (0: wait)
    config.sequence_length = 5
    config.sequence_lengths = ()  # e.g. (3, 5, 10, 15): the paper's sweep over test-time sequence lengths
    config.ks = (1, 5, 10)
    config.top_k = 25  # predictions saved per query (and written to the MSLS challenge submission)
    config.chunk_size = 65536  # database descriptors searched at a time
    config.store_dtype = "float32"  # database descriptors on disk: float32 or float16
    config.search_mode = "stream"  # or "resident": the database held split over the devices (must fit them)
    config.search_backend = "auto"  # stream mode: "jax", "faiss", or "auto" (faiss on CPU when installed)
    # Compact descriptors and approximate search (docs/evaluation.md). Published numbers use neither: exact search
    # over full descriptors.
    config.projection = config_dict.ConfigDict(dataclasses.asdict(ProjectionSettings()))  # dim=0: full descriptors
    config.index = config_dict.ConfigDict(dataclasses.asdict(IndexSettings()))  # kind="exact": no index
    # Images of the first N queries with their top max(ks) matches, green where correct, red where wrong
    config.save_predictions = 0
    config.save_only_wrong = False  # only queries whose first match is wrong
    # Several hosts, as in training: every process describes its share and keeps its database rows, every process
    # searches its own rows, and process 0 merges the lists and writes the results.
    config.distributed = config_dict.ConfigDict(dict(DISTRIBUTED_DEFAULTS))
    return config
