"""Bad input and faults as a careless user meets them: refused with one line naming the file, key or argument, and no
silent wrong result."""

import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from ml_collections import ConfigDict
from safetensors.numpy import load_file, save_file

from jax_processes import jax_process_env
from unipr3d_jax.config_files import load_config_file
from unipr3d_jax.convert import main as convert_main
from unipr3d_jax.data.salad_lists import nordland
from unipr3d_jax.eval_settings import check_config
from unipr3d_jax.training.settings import ConfigError
from unipr3d_jax.training.workdir import WorkdirLock, check_resumed_config

REPO = Path(__file__).parent.parent


def _eval(tmp_path, *overrides):
    return subprocess.run([sys.executable, str(REPO / "eval.py"), "--config", f"{REPO / 'configs/eval.py'}:nordland",
                           f"--config.workdir={tmp_path / 'eval'}", *overrides], capture_output=True, text=True)


def _nordland_descriptors(tmp_path, corrupt=None) -> Path:
    places = nordland("unused")
    rng = np.random.default_rng(0)
    database = rng.standard_normal((len(places.database), 8)).astype(np.float32)
    queries = rng.standard_normal((len(places.queries), 8)).astype(np.float32)
    if corrupt:
        corrupt(database, queries)
    path = tmp_path / "descriptors.npz"
    np.savez(path, database=database, queries=queries)
    return path


@pytest.mark.slow
def test_non_finite_descriptors_are_refused_naming_the_rows(tmp_path):
    def corrupt(database, queries):
        database[7, 3] = np.nan
        queries[2] = np.inf

    result = _eval(tmp_path, f"--config.descriptors={_nordland_descriptors(tmp_path, corrupt)}")
    assert result.returncode == 2, result.stderr
    lines = result.stderr.strip().splitlines()
    assert lines[-1] == "error: nordland database: 1 of 27592 descriptors hold NaN or infinite values (rows [7])"
    assert "Traceback" not in result.stderr


@pytest.mark.parametrize("key, value", [("store_dtype", "int8"), ("ks", (0, 5)), ("top_k", -1), ("batch_size", 0)])
def test_eval_settings_are_checked_before_anything_runs(key, value):
    """eval.py's first check, on the settings alone (its one error line: test_unknown_or_malformed_settings_...)."""
    config = load_config_file(f"{REPO / 'configs/eval.py'}:nordland")
    config[key] = value
    with pytest.raises(ValueError) as refusal:
        check_config(config)
    assert str(refusal.value).startswith(f"config.{key}: ") and ";" not in str(refusal.value)


@pytest.mark.parametrize("alpha", ["nan", "-1", "inf"])
def test_converter_refuses_a_lora_alpha_that_is_not_finite_and_positive(tmp_path, fixtures_dir, alpha, capsys):
    with pytest.raises(SystemExit) as exit_code:
        convert_main([str(fixtures_dir / "unipr3d_tiny.safetensors"), str(tmp_path / "out"), "--lora-alpha", alpha])
    assert exit_code.value.code == 2
    assert "argument --lora-alpha: expected a finite positive number" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


def test_non_finite_weights_are_refused_unless_allowed(tmp_path, fixtures_dir, capsys):
    tensors = load_file(fixtures_dir / "vggt_tiny.safetensors")
    tensors["aggregator.frame_blocks.1.mlp.fc2.bias"][:3] = np.nan
    save_file(tensors, tmp_path / "broken.safetensors")
    assert convert_main([str(tmp_path / "broken.safetensors"), str(tmp_path / "out")]) == 1
    error = capsys.readouterr().err
    assert "1 tensor(s) hold NaN or infinite values: aggregator.frame_blocks.1.mlp.fc2.bias (3 values)" in error
    assert not (tmp_path / "out").exists()
    assert convert_main([str(tmp_path / "broken.safetensors"), str(tmp_path / "out"), "--allow-non-finite"]) == 0


def test_bfloat16_safetensors_convert_like_bfloat16_pt_files(tmp_path, fixtures_dir):
    import torch

    from unipr3d_jax.weights.checkpoint_files import open_checkpoint

    tensors = {k: torch.from_numpy(v).bfloat16() for k, v in load_file(fixtures_dir / "vggt_tiny.safetensors").items()}
    from safetensors.torch import save_file as save_torch_file

    save_torch_file(tensors, str(tmp_path / "bf16.safetensors"))
    torch.save(tensors, tmp_path / "bf16.pt")
    with open_checkpoint(tmp_path / "bf16.safetensors") as st, open_checkpoint(tmp_path / "bf16.pt") as pt:
        for key in st.shapes:
            np.testing.assert_array_equal(st.get(key), pt.get(key))
    assert convert_main([str(tmp_path / "bf16.safetensors"), str(tmp_path / "out")]) == 0


@pytest.mark.slow
def test_a_second_run_on_a_workdir_is_refused_and_a_dead_holder_frees_it(tmp_path):
    first = WorkdirLock(tmp_path)
    first.acquire()
    with pytest.raises(ConfigError, match=rf"{tmp_path} is in use by a running train.py \(pid \d+\)"):
        WorkdirLock(tmp_path).acquire()
    first.release()
    holder = subprocess.Popen([sys.executable, "-c", "import sys, time; sys.path.insert(0, sys.argv[1]); "
                               "from unipr3d_jax.training.workdir import WorkdirLock; "
                               "lock = WorkdirLock(sys.argv[2]); lock.acquire(); print('held', flush=True); "
                               "time.sleep(60)",
                               str(REPO), str(tmp_path)], stdout=subprocess.PIPE, text=True)
    assert holder.stdout.readline().strip() == "held"
    with pytest.raises(ConfigError, match="in use"):
        WorkdirLock(tmp_path).acquire()
    holder.send_signal(signal.SIGKILL)
    holder.wait()
    again = WorkdirLock(tmp_path)
    again.acquire()  # the killed run's lock went with it
    again.release()


def test_resuming_with_other_model_or_data_settings_is_refused_naming_them(tmp_path):
    stored = {"max_steps": 10, "log_every_steps": 10, "checkpoint": {"every_steps": 5, "keep": 3},
              "model": {"backbone": {"embed_dim": 64}}, "data": {"root": "/data/msls", "workers": 0},
              "optimizer": {"learning_rate": 1e-5}, "resume_with_changes": False}
    (tmp_path / "config.json").write_text(json.dumps(stored))

    def config(**changes):
        values = json.loads(json.dumps(stored))
        for dotted, value in changes.items():
            *parents, leaf = dotted.split("__")
            node = values
            for part in parents:
                node = node[part]
            node[leaf] = value
        return ConfigDict(values)

    check_resumed_config(tmp_path / "config.json", config(max_steps=50, checkpoint__every_steps=2, data__workers=4))
    with pytest.raises(ConfigError, match=r"data\.root, model\.backbone\.embed_dim, optimizer\.learning_rate "
                                          r"\(stored in"):
        check_resumed_config(tmp_path / "config.json", config(model__backbone__embed_dim=32,
                                                               optimizer__learning_rate=1e-3, data__root="/x"))
    check_resumed_config(tmp_path / "config.json", config(model__backbone__embed_dim=32, resume_with_changes=True))


@pytest.mark.slow
@pytest.mark.parametrize("command, named", [(["train.py", "--config", "configs/seq5.py", "--config.bogus=1"], "bogus"),
                                            (["train.py", "--config", "seq5:bf16,bf61"], "unknown config variant 'bf61'"),
                                            (["eval.py", "--config", "eval:nordland,nordlnd", "--config.checkpoint=m"],
                                             "config.datasets (the --config variant): unknown ['nordlnd']"),
                                            (["eval.py", "--config.model.width=1"], "model"),
                                            (["eval.py", "--config.batch_size=many"], "many")])
def test_unknown_or_malformed_settings_get_one_error_line(command, named):
    result = subprocess.run([sys.executable, *command], cwd=REPO, capture_output=True, text=True)
    assert result.returncode == 2 and "Traceback" not in result.stderr, result.stderr
    (message,) = result.stderr.strip().splitlines()
    assert message.startswith("error: ") and named in message


def test_names_that_leave_the_dataset_folder_are_refused_by_the_readers(tmp_path):
    from fakes.datasets import msls_rows, write_jpeg, write_msls_folder

    from unipr3d_jax.data.msls import read_folder
    from unipr3d_jax.data.records import DatasetError
    from unipr3d_jax.data.vg_format import list_images

    folder = tmp_path / "msls" / "train_val" / "cph" / "query"
    keys = write_msls_folder(folder, msls_rows([("s", [0, 1], [(0.0, 0.0), (2.0, 0.0)])]), seed=3)
    for csv in folder.glob("*.csv"):
        csv.write_text(csv.read_text().replace(keys[1], "../../../../../../x/secret"))
    with pytest.raises(DatasetError, match=r"seq_info.csv: row 1 names .*secret.jpg', which is absolute or leaves"):
        read_folder(tmp_path / "msls", "train_val/cph/query")

    write_jpeg(tmp_path / "sfxl" / "database" / "a.jpg", 0)
    listing = tmp_path / "sfxl" / "database_images_paths.txt"
    listing.write_text("a.jpg\n../../outside.jpg\n")
    with pytest.raises(DatasetError, match=r"database_images_paths.txt: row 1 names 'database/../../outside.jpg'"):
        list_images(tmp_path / "sfxl", "database")
    listing.write_text("a.jpg\nb.jpg\n")
    with pytest.raises(DatasetError, match=r"1 listed image\(s\) do not exist .* row 1 \(database/b.jpg\)"):
        list_images(tmp_path / "sfxl", "database")


def test_a_gsv_cities_row_whose_city_id_leaves_the_folder_or_repeats_is_refused(tmp_path):
    from unipr3d_jax.data.gsv_cities import gsv_places
    from unipr3d_jax.data.records import DatasetError
    from unipr3d_jax.data.synthetic import write_gsv_cities

    write_gsv_cities(tmp_path, cities=("Bangkok",), places=4, size_hw=(28, 28), workers=1)
    table = tmp_path / "Dataframes" / "Bangkok.csv"
    header, first, *rest = table.read_text().splitlines()
    city = header.split(",").index("city_id")
    fields = first.split(",")
    fields[city] = "../../x"
    table.write_text("\n".join([header, ",".join(fields), *rest]) + "\n")
    with pytest.raises(DatasetError, match=r"Bangkok.csv: row 0 names 'Images/\.\./\.\./x/"):
        gsv_places(tmp_path, ("Bangkok",))
    table.write_text("\n".join([header, first, first, *rest]) + "\n")
    with pytest.raises(DatasetError, match=r"Bangkok.csv: row 1 names Images/.* again \(first in Bangkok.csv row 0\)"):
        gsv_places(tmp_path, ("Bangkok",))


def test_readers_name_the_row_of_a_bad_value_accept_a_bom_and_refuse_duplicated_rows(tmp_path):
    from fakes.datasets import msls_rows, vg_name, write_msls_folder

    from unipr3d_jax.data.msls import read_folder
    from unipr3d_jax.data.records import DatasetError
    from unipr3d_jax.data.vg_format import utm_of

    folder = tmp_path / "msls" / "train_val" / "cph" / "database"
    keys = write_msls_folder(folder, msls_rows([("s", [0, 1, 2], [(0.0, 0.0), (2.0, 0.0), (4.0, 0.0)])]), seed=5)
    for csv in folder.glob("*.csv"):  # as a spreadsheet saves them
        csv.write_bytes(b"\xef\xbb\xbf" + csv.read_bytes())
    assert read_folder(tmp_path / "msls", "train_val/cph/database").keys == keys

    post = folder / "postprocessed.csv"
    original = post.read_text(encoding="utf-8-sig")
    lines = original.splitlines()
    fields = lines[2].split(",")
    fields[lines[0].split(",").index("easting")] = "nan"
    post.write_text("\n".join([lines[0], lines[1], ",".join(fields), *lines[3:]]) + "\n")
    with pytest.raises(DatasetError, match=r"postprocessed.csv: column 'easting' row 1 is 'nan', expected a finite"):
        read_folder(tmp_path / "msls", "train_val/cph/database")
    post.write_text(original)

    seq = folder / "seq_info.csv"
    header, first, *rest = seq.read_text(encoding="utf-8-sig").splitlines()
    seq.write_text("\n".join([header, first, first, *rest[1:]]) + "\n")
    with pytest.raises(DatasetError, match=rf"seq_info.csv: column 'key' repeats '{keys[0]}' in rows 0 and 1"):
        read_folder(tmp_path / "msls", "train_val/cph/database")

    with pytest.raises(DatasetError, match=r"@inf@.*the easting/northing fields 'inf', .* are not finite"):
        utm_of([vg_name(1.0, 2.0), vg_name(1.0, 2.0).replace(f"@{1.0:010.2f}@", "@inf@", 1)])


def test_an_empty_evaluation_set_is_refused_naming_it(tmp_path):
    from unipr3d_jax.data.records import DatasetError, PlaceSet
    from unipr3d_jax.evaluation import score

    empty = PlaceSet("tokyo247", tmp_path, (("db.jpg",),), (), ())
    with pytest.raises(DatasetError, match=r"tokyo247 under .*: 1 database and 0 query items"):
        score(empty, np.zeros((1, 4), np.float32), np.zeros((0, 4), np.float32))


def test_a_checkpoint_the_disk_refuses_is_one_error_and_the_earlier_ones_stay(tmp_path, monkeypatch):
    from unipr3d_jax.training.checkpoints import CheckpointWriteError, TrainCheckpoints

    checkpoints = TrainCheckpoints(tmp_path, every_steps=1, keep=3)
    state = {"w": np.arange(4, dtype=np.float32)}
    assert checkpoints.save(1, state, {"epoch": 0}, "sha")

    def full_disk(*args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(checkpoints._manager, "save", full_disk)
    with pytest.raises(CheckpointWriteError, match=r"cannot write the checkpoint of step 2 \(\[Errno 28\] No space "
                                                   r"left on device\); nothing of it was left behind; the earlier "
                                                   r"checkpoints \[1\] are intact"):
        checkpoints.save(2, state, {"epoch": 0}, "sha")
    monkeypatch.undo()
    restored, data, frozen = checkpoints.restore(1, state)
    np.testing.assert_array_equal(restored["w"], state["w"])
    assert data == {"epoch": 0} and frozen == "sha"
    checkpoints.close()


def test_an_incomplete_model_directory_is_one_line_naming_it(tmp_path, fixtures_dir):
    import shutil

    from unipr3d_jax import load_unipr3d
    from unipr3d_jax.weights.model_dir import ModelDirError

    target = tmp_path / "model"
    shutil.copytree(fixtures_dir / "model_dir_v0" / "unipr3d_tiny", target)
    for data in (target / "variables" / "ocdbt.process_0" / "d").iterdir():
        data.unlink()  # a copy that stopped half-way
    with pytest.raises(ModelDirError, match=rf"{target / 'variables'}: .*(incomplete or damaged)"):
        load_unipr3d(target)


def test_place_search_arguments_are_checked_where_they_are_parsed(tmp_path, capsys):
    from unipr3d_jax.place_index import main as place_index_main

    for bad in (["--video-stride", "0"], ["--top-k", "-1"]):
        with pytest.raises(SystemExit) as exit_code:
            place_index_main(["query", "--images", str(tmp_path), "--index", str(tmp_path), *bad])
        assert exit_code.value.code == 2
        assert f"argument {bad[0]}: expected a positive integer" in capsys.readouterr().err
    for bad in (["--num-processes", "2"], ["--num-processes", "2", "--coordinator-address", "localhost:1234",
                                           "--process-id", "2"]):
        assert place_index_main(["query", "--images", str(tmp_path), "--index", str(tmp_path), *bad]) == 1
        assert "--num-processes 2: needs --coordinator-address host:port and a --process-id in 0..1" in (
            capsys.readouterr().err)
    assert place_index_main(["query", "--images", str(tmp_path), "--index", str(tmp_path), "--num-processes", "2",
                             "--coordinator-address", "localhost:notaport"]) == 1
    assert "error: --coordinator-address: expected host:port with a port in 1-65535, got 'localhost:notaport'" in (
        capsys.readouterr().err)


def test_bad_positions_are_refused_naming_the_row(tmp_path):
    from unipr3d_jax.data.records import DatasetError
    from unipr3d_jax.place_index.positions import read_positions

    (tmp_path / "walk.csv").write_text("\ufeffname,lat,lon\na.jpg,40.44,-79.99\nb.jpg,north,-79.98\n")
    with pytest.raises(DatasetError, match=r"walk.csv: column 'lat' row 1 is 'north', expected a number"):
        read_positions(tmp_path / "walk.csv")
    (tmp_path / "walk.csv").write_text("name,x,y\na.jpg,0,0\nb.jpg,3,4\n")
    assert read_positions(tmp_path / "walk.csv") == {"a.jpg": (0.0, 0.0), "b.jpg": (3.0, 4.0)}


@pytest.mark.slow
@pytest.mark.parametrize("address, timeout, problem", [
    ("localhost:notaport", 120, "expected host:port with a port in 1-65535, got 'localhost:notaport'"),
    (None, 3, "process 1 of 2 did not join localhost:"),  # nobody listens: process 0 never came up
])
def test_distributed_start_up_fails_fast_with_one_line(tmp_path, address, timeout, problem):
    from fakes.network import free_port

    address = address or f"localhost:{free_port()}"
    finished = _eval(tmp_path, "--config.descriptors=unused.npz", "--config.distributed.enabled=True",
                     f"--config.distributed.coordinator_address={address}", "--config.distributed.num_processes=2",
                     "--config.distributed.process_id=1", f"--config.distributed.initialization_timeout={timeout}")
    assert finished.returncode == 2 and problem in finished.stderr, finished.stderr[-2000:]
    assert "Traceback" not in finished.stderr and "Check failure" not in finished.stderr


@pytest.mark.slow
def test_a_failure_to_draw_predictions_keeps_the_results_and_is_reported_after_them(tmp_path):
    # The precomputed descriptors' images are not on disk (data_root "unused"): drawing them fails, scoring not.
    result = _eval(tmp_path, f"--config.descriptors={_nordland_descriptors(tmp_path)}", "--config.save_predictions=2")
    assert result.returncode == 2 and "Traceback" not in result.stderr
    assert "nordland" in result.stdout and "R@1" in result.stdout  # the table
    assert json.loads((tmp_path / "eval" / "results.json").read_text())["nordland"]["num_queries"] == 2760
    assert result.stderr.strip().splitlines()[-1].startswith(
        f"error: the prediction images were not drawn (the results are saved in {tmp_path / 'eval' / 'results.json'}): "
        "nordland: ")


@pytest.mark.parametrize("command", ["convert", "export"])
def test_a_full_disk_is_one_error_line_and_leaves_nothing(tmp_path, fixtures_dir, command):
    # Files may not grow past 64 KiB: the writes fail as on a full disk (EFBIG, not a signal). Set by the shell, not
    # by a preexec_fn: Python code between fork and exec in this (multithreaded JAX) process could deadlock.
    small_files = ["bash", "-c", 'ulimit -f 64 && trap "" XFSZ && exec "$@"', "bash"]
    model = fixtures_dir / "model_dir_v0" / "unipr3d_tiny"
    arguments = {"convert": [str(fixtures_dir / "unipr3d_tiny.safetensors"), "--dino-num-heads", "4"],
                 "export": [str(model), "--format", "stablehlo", "--image-size", "42x56"]}[command]
    out = tmp_path / "out"
    finished = subprocess.run([*small_files, sys.executable, "-m", f"unipr3d_jax.{command}", *arguments[:1], str(out),
                               *arguments[1:]], capture_output=True, text=True, timeout=300)
    assert finished.returncode == 1
    errors = [line for line in finished.stderr.strip().splitlines() if not line.startswith("load_unipr3d(")]
    assert len(errors) == 1 and errors[0].startswith(f"error: {out}: not written ("), finished.stderr[-3000:]
    assert errors[0].endswith("; nothing of it was left behind")
    assert [p.relative_to(tmp_path) for p in tmp_path.rglob("*")] == []


def _without_platforms() -> dict:
    return {k: v for k, v in os.environ.items() if k != "JAX_PLATFORMS"}


def test_a_command_starts_without_the_plugins_errors_where_there_is_no_accelerator():
    """The project's environment holds the planner's TPU and GPU plugins (the Makefile installs them with dev)."""
    result = subprocess.run([sys.executable, str(REPO / "train.py"), "--config", f"{REPO / 'configs/seq5.py'}:tiny",
                             "--config.mesh.devices=1"], capture_output=True, text=True, env=_without_platforms(),
                            timeout=120)
    assert result.returncode == 2  # past the device count: JAX has looked for devices
    assert result.stderr.splitlines() == ["error: config.data.root: set it to the msls dataset folder"], result.stderr


@pytest.mark.parametrize("setting, gpu_seen, other_plugin, platforms",
                         [(None, False, False, "cpu"), (None, True, False, ""), ("", False, False, ""),
                          ("cpu", True, False, "cpu"), (None, False, True, "")])
def test_the_platform_is_left_to_jax_where_it_sees_an_accelerator_or_the_user_chose(tmp_path, setting, gpu_seen,
                                                                                    other_plugin, platforms):
    """JAX's probes stand in for a GPU; a plugin of another vendor (a namespace module of jax_plugins, as Metal's)
    is one whose hardware they cannot see."""
    env = _without_platforms() if setting is None else dict(os.environ, JAX_PLATFORMS=setting)
    if other_plugin:
        (tmp_path / "jax_plugins" / "metal_plugin").mkdir(parents=True)
        (tmp_path / "jax_plugins" / "metal_plugin" / "__init__.py").write_text("")
        env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(tmp_path), env.get("PYTHONPATH")]))
    probe = ("import jax; from jax._src import hardware_utils; "
             f"hardware_utils.has_visible_nvidia_gpu = lambda: {gpu_seen}; "
             "import unipr3d_jax; print(repr(jax.config.jax_platforms or ''))")
    result = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, env=env, timeout=120)
    assert result.returncode == 0 and result.stdout.strip() == repr(platforms), result.stderr


def test_a_projection_file_without_its_settings_is_one_error_line_naming_it(tmp_path, fixtures_dir):
    path = tmp_path / "projection.safetensors"
    save_file({"mean": np.zeros(3, np.float32), "components": np.eye(2, 3, dtype=np.float32),
               "variances": np.ones(2, np.float32)}, str(path),
              metadata={"format": "unipr3d-projection", "format_version": "1"})  # no "settings"
    result = _eval(tmp_path, f"--config.checkpoint={fixtures_dir / 'unipr3d_tiny.safetensors'}",
                   f"--config.projection.file={path}")
    assert result.returncode == 2 and "Traceback" not in result.stderr, result.stderr[-3000:]
    assert result.stderr.strip().splitlines()[-1] == (
        f"error: {path}: projection metadata 'settings' is missing or unreadable (KeyError('settings')); expected "
        "JSON with whiten, normalize and samples (fit the projection again)")


def test_a_resident_search_past_the_address_space_limit_says_what_it_needs_and_which_setting_lowers_it(tmp_path):
    """eval.py under a real `ulimit -v`, set once the command is imported and JAX has started (its threads and pools
    map a few GiB, which a limit set before would have to guess): 600 MiB of room for a 216 MiB database and its
    queries. One malloc arena: each thread's own arena reserves 64 MiB of address space, as many as threads happen
    to start, which made the room left for the database vary from run to run."""
    places = nordland("unused")
    rng = np.random.default_rng(0)
    path = tmp_path / "descriptors.npz"
    np.savez(path, database=rng.standard_normal((len(places.database), 2048), dtype=np.float32),
             queries=rng.standard_normal((len(places.queries), 2048), dtype=np.float32))
    limited = ("import os, resource, runpy, sys, jax; import unipr3d_jax.eval_command; jax.devices()\n"
               "mapped = int(open('/proc/self/statm').read().split()[0]) * os.sysconf('SC_PAGE_SIZE')\n"
               "resource.setrlimit(resource.RLIMIT_AS, (mapped + 600 * 2 ** 20, resource.RLIM_INFINITY))\n"
               "sys.argv = sys.argv[1:]\n"
               "runpy.run_path(sys.argv[0], run_name='__main__')\n")
    result = subprocess.run([sys.executable, "-c", limited, str(REPO / "eval.py"), "--config",
                             f"{REPO / 'configs/eval.py'}:nordland", f"--config.workdir={tmp_path / 'eval'}",
                             f"--config.descriptors={path}", "--config.search_mode=resident"],
                            capture_output=True, text=True, env=jax_process_env(MALLOC_ARENA_MAX="1"), timeout=300)
    assert result.returncode == 2 and "Traceback" not in result.stderr, result.stderr[-3000:]
    last = result.stderr.strip().splitlines()[-1]
    assert last.startswith("error: search_mode 'resident': the database (27,592 x 2048) needs 0.21 GiB on each of 1 "
                           "devices, over 1/3 of the ") and last.endswith(" GiB free on the fullest; use search_mode "
                                                                          "'stream' (any size)"), last


@pytest.fixture(scope="module")
def converted(tmp_path_factory, fixtures_dir):
    """A model directory as the converter writes it now (files.json lists its files)."""
    target = tmp_path_factory.mktemp("converted") / "model"
    assert convert_main([str(fixtures_dir / "unipr3d_tiny.safetensors"), str(target)]) == 0
    return target


def _largest_array_file(model: Path) -> Path:
    return max((model / "variables" / "ocdbt.process_0" / "d").iterdir(), key=lambda p: p.stat().st_size)


@pytest.mark.parametrize("damage, problem", [
    (Path.unlink, "missing (listed in {files}); the model directory is incomplete"),
    (lambda p: p.write_bytes(p.read_bytes()[:1000]), "1000 bytes where {files} records "),
    (lambda p: p.write_bytes(p.read_bytes()[:5000] + b"\x55" + p.read_bytes()[5001:]),  # decompresses without a word
     "its sha256 differs from the one {files} records; the model directory is damaged"),
])
def test_a_model_directory_with_a_missing_or_damaged_array_file_is_refused_naming_it(converted, tmp_path, damage,
                                                                                      problem):
    import shutil

    model = tmp_path / "model"
    shutil.copytree(converted, model)
    array_file = _largest_array_file(model)
    damage(array_file)
    exported = subprocess.run([sys.executable, "-m", "unipr3d_jax.export", str(model), str(tmp_path / "out"),
                               "--format", "stablehlo", "--frames", "1", "--image-size", "56x70"],
                              capture_output=True, text=True, env=jax_process_env(), timeout=300)
    assert exported.returncode == 1 and not (tmp_path / "out").exists(), exported.stderr[-3000:]
    line, = exported.stderr.splitlines()
    assert line.startswith(f"error: {array_file}: " + problem.format(files=model / "files.json")), line


def test_a_model_directory_of_an_earlier_format_missing_an_array_file_is_one_line_without_storage_internals(
        tmp_path, fixtures_dir):
    import shutil

    model = tmp_path / "model"
    shutil.copytree(fixtures_dir / "model_dir_v0" / "unipr3d_tiny", model)  # no files.json
    _largest_array_file(model).unlink()
    exported = subprocess.run([sys.executable, "-m", "unipr3d_jax.export", str(model), str(tmp_path / "out"),
                               "--format", "stablehlo", "--frames", "1", "--image-size", "56x70"],
                              capture_output=True, text=True, env=jax_process_env(), timeout=300)
    line, = exported.stderr.splitlines()  # the log held 56,515 lines of asyncio's task reports before
    assert exported.returncode == 1 and line.startswith(
        f"error: {model / 'variables'}: the stored arrays cannot be read, the checkpoint is incomplete or damaged "
        "(FAILED_PRECONDITION: Error reading ") and "TensorStore" not in line, line
