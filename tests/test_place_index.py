"""Place search over users' own images: build, append, query, refusal of another model's index, a killed build
resumed."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import jax
import numpy as np
import pytest

from jax_processes import jax_process_env
from unipr3d_jax.convert import main as convert_main
from unipr3d_jax.data.synthetic import CONDITIONS, Street, render
from unipr3d_jax.place_index import main
from unipr3d_jax.place_index.storage import read_index

SIZE = "70x112"


@pytest.fixture(scope="module")
def setup(tmp_path_factory, fixtures_dir):
    import cv2

    root = tmp_path_factory.mktemp("places")
    assert convert_main([str(fixtures_dir / "unipr3d_tiny.safetensors"), str(root / "model"),
                         "--dino-num-heads", "4"]) == 0
    street = Street.random(200, 1)
    for folder, xs, condition in (("walk1", range(0, 60, 10), "day"), ("walk2", range(60, 100, 10), "day"),
                                  ("new", (20.5, 70.5), "dusk")):
        rows = ["name,x,y"]
        for i, x in enumerate(xs):
            name = f"{folder}_{i:03d}.jpg"
            cv2.imwrite(str(root / folder / name) if (root / folder).is_dir() else _mkdir(root / folder, name),
                        render(street, x, CONDITIONS[condition], (70, 112))[..., ::-1])
            rows.append(f"{name},{x},0")
        (root / f"{folder}.csv").write_text("\n".join(rows) + "\n")
    return root


def _mkdir(folder, name):
    folder.mkdir(parents=True, exist_ok=True)
    return str(folder / name)


@pytest.mark.slow
def test_build_append_query(setup, capsys):
    from unipr3d_jax import load_unipr3d
    from unipr3d_jax.inference import compiled_programs
    from unipr3d_jax.sharding import make_mesh

    root = setup

    def compilations():
        return sum(p._cache_size() for p in compiled_programs(load_unipr3d(root / "model")[0], make_mesh()).values())

    compiled = compilations()
    index = root / "index"
    common = ["--index", str(index), "--checkpoint", str(root / "model"), "--image-size", SIZE]
    assert main(["build", "--images", str(root / "walk1"), "--positions", str(root / "walk1.csv"), *common]) == 0
    assert main(["build", "--images", str(root / "walk2"), "--positions", str(root / "walk2.csv"), *common]) == 0
    assert "10 items (4 added)" in capsys.readouterr().out
    descriptors = read_index(index)[1]
    assert descriptors.shape == (10, 352)
    assert main(["query", "--index", str(index), "--images", str(root / "new"), "--positions", str(root / "new.csv"),
                 "--top-k", "3", "--visualize", str(root / "grids")]) == 0
    out = capsys.readouterr().out
    assert out.count("  1. ") == 2 and " m away" in out
    assert sorted(p.name for p in (root / "grids").glob("*_matches.jpg")) == ["new_000_matches.jpg",
                                                                             "new_001_matches.jpg"]
    # Three commands over 6, 4 and 2 images, each loading the model again: at most one new compilation in all.
    assert compilations() - compiled <= 1


@pytest.mark.slow
def test_a_compact_index_keeps_its_projection_on_append_and_is_searched_through_its_hnsw_graph(setup, capsys):
    """PCA fitted on the first build's descriptors (4 of 352 dimensions, whitened), applied to the appended and
    the query images as they are described; the HNSW graph is rebuilt over every item on each build."""
    from unipr3d_jax import load_unipr3d
    from unipr3d_jax.place_index.descriptors import describe
    from unipr3d_jax.place_index.frames import list_frames, make_items
    from unipr3d_jax.retrieval import brute_force_search
    from unipr3d_jax.retrieval.projection import fit_projection, load_projection, moments_of

    root, index = setup, setup / "compact"
    common = ["--index", str(index), "--checkpoint", str(root / "model"), "--image-size", SIZE]
    assert main(["build", "--images", str(root / "walk1"), *common, "--projection-dim", "4", "--whiten",
                 "--index-kind", "hnsw", "--hnsw-m", "8"]) == 0
    meta, first = read_index(index)
    assert first.shape == (6, 4) and meta["parts"][0]["approximate"] == "approximate-0.safetensors"
    projection = load_projection(index / meta["projection"])
    assert projection.samples == 6 and projection.whiten
    model, variables = load_unipr3d(root / "model")

    def full(folder):
        return describe(model, variables, make_items(list_frames(root / folder, root / "unused"), 1), (70, 112), 8)[0]

    walk1 = full("walk1")
    refitted = fit_projection(moments_of(walk1), 4, whiten=True)
    signs = np.sign((refitted(walk1) * first).sum(axis=0))
    np.testing.assert_allclose(first, refitted(walk1) * signs, rtol=0, atol=1e-5)

    assert main(["build", "--images", str(root / "walk2"), *common]) == 0  # the projection and the index kind kept
    meta, both = read_index(index)
    assert both.shape == (10, 4) and meta["parts"][0]["approximate"] == "approximate-1.safetensors"
    assert not (index / "approximate-0.safetensors").exists()
    np.testing.assert_array_equal(both[:6], first)
    np.testing.assert_allclose(both[6:], projection(full("walk2")), rtol=0, atol=1e-5)
    assert main(["build", "--images", str(root / "walk2"), *common, "--projection-dim", "3"]) == 1
    assert "keeps the projection of its first build" in capsys.readouterr().err

    assert main(["query", "--index", str(index), "--images", str(root / "new"), "--top-k", "3"]) == 0
    listed = [line.split()[1] for line in capsys.readouterr().out.splitlines() if line.startswith("  ")]
    _, expected = brute_force_search(projection(full("new")), both, 3)  # a 10-node graph is searched whole
    assert listed == [meta["entries"][j]["item"][0] for j in expected.ravel()]


@pytest.mark.slow
def test_index_of_another_model_or_length_is_refused(setup, capsys, fixtures_dir):
    root = setup
    index = root / "index_seq"
    assert main(["build", "--images", str(root / "walk1"), "--index", str(index), "--checkpoint", str(root / "model"),
                 "--image-size", SIZE, "--sequence-length", "3"]) == 0
    capsys.readouterr()
    assert main(["build", "--images", str(root / "walk2"), "--index", str(index), "--checkpoint", str(root / "model"),
                 "--image-size", SIZE]) == 1
    error = capsys.readouterr().err
    assert "built with other settings" in error and "sequence_length" in error
    assert read_index(index)[1].shape == (4, 352)  # 6 frames, windows of 3
    # Windows reuse each frame's DINOv2 pass; the descriptors are those of describing each window on its own.
    from unipr3d_jax import load_unipr3d
    from unipr3d_jax.data.decode import load_image
    from unipr3d_jax.place_index.frames import make_items

    model, variables = load_unipr3d(root / "model")
    items = make_items(sorted((root / "walk1").glob("*.jpg")), 3)
    size = tuple(int(v) for v in SIZE.split("x"))
    images = np.stack([[load_image(p, size) for p in item] for item in items])
    naive = np.asarray(jax.jit(model.apply)(variables, images))
    np.testing.assert_allclose(read_index(index)[1], naive, atol=2e-6, rtol=0)
    other = root / "model_base_only"
    assert convert_main([str(fixtures_dir / "unipr3d_tiny.safetensors"), str(other), "--dino-num-heads", "4",
                         "--stored-lora", "ignore"]) == 0
    capsys.readouterr()
    assert main(["query", "--index", str(index), "--images", str(root / "new"), "--checkpoint", str(other)]) == 1
    assert "built by another model" in capsys.readouterr().err


@pytest.mark.slow
def test_a_build_while_another_runs_is_refused_and_sequential_builds_keep_every_item(setup, capsys):
    root, index = setup, setup / "index_locked"
    build = ["build", "--index", str(index), "--checkpoint", str(root / "model"), "--image-size", SIZE]
    holder = subprocess.Popen([sys.executable, "-c", "import sys, time; "
                               "from unipr3d_jax.folder_lock import FolderLock; "
                               "from unipr3d_jax.place_index.build import BUILD_LOCK; "
                               "lock = FolderLock(sys.argv[1], BUILD_LOCK, 'a running place index build', ''); "
                               "lock.acquire(); print('held', flush=True); time.sleep(120)", str(index)],
                              stdout=subprocess.PIPE, text=True)  # another process, in the middle of its build
    try:
        assert holder.stdout.readline().strip() == "held"
        assert main([*build, "--images", str(root / "walk1")]) == 1
        assert f"{index} is in use by a running place index build (pid {holder.pid})" in capsys.readouterr().err
    finally:
        holder.kill()
        holder.wait()
    assert not (index / "index.json").exists()
    assert main([*build, "--images", str(root / "walk1")]) == 0 and main([*build, "--images", str(root / "walk2")]) == 0
    assert [Path(e["item"][0]).parent.name for e in read_index(index)[0]["entries"]] == ["walk1"] * 6 + ["walk2"] * 4


class _Killed(Exception):
    pass


@pytest.mark.slow
def test_an_index_of_photos_in_a_bucket_built_into_the_bucket_appended_to_and_queried(setup, gcs, tmp_path,
                                                                                     monkeypatch, capsys):
    from unipr3d_jax.locations import location

    root, bucket = setup, location(gcs.make_bucket("places"))
    for folder in ("walk1", "walk2", "new"):
        for image in sorted((root / folder).iterdir()):
            (bucket / "photos" / folder / image.name).write_bytes(image.read_bytes())
        (bucket / f"{folder}.csv").write_bytes((root / f"{folder}.csv").read_bytes())
    monkeypatch.chdir(tmp_path)  # where a URL taken for a local path would make a folder "gs:"
    in_bucket = ["--index", f"{bucket}/index", "--checkpoint", str(root / "model"), "--image-size", SIZE]
    local = ["--index", str(tmp_path / "local"), "--checkpoint", str(root / "model"), "--image-size", SIZE]
    for walk in ("walk1", "walk2"):
        assert main(["build", "--images", f"{bucket}/photos/{walk}", "--positions", f"{bucket}/{walk}.csv",
                     *in_bucket]) == 0
        assert main(["build", "--images", str(root / walk), *local]) == 0
    assert "10 items (4 added)" in capsys.readouterr().out
    (meta, descriptors), (_, expected) = read_index(bucket / "index"), read_index(tmp_path / "local")
    np.testing.assert_array_equal(descriptors, expected)  # the same program on the same inputs
    assert [e["item"] for e in meta["entries"]][:2] == [[f"{bucket}/photos/walk1/walk1_00{i}.jpg"] for i in (0, 1)]
    assert sorted(p.name for p in (bucket / "index").iterdir()) == ["descriptors-1.npy", "index.json"]
    assert main(["query", "--images", f"{bucket}/photos/new", "--positions", f"{bucket}/new.csv", "--top-k", "3",
                 "--index", f"{bucket}/index"]) == 0
    out = capsys.readouterr().out
    assert out.count("  1. gs://places/photos/walk") == 2 and " m away" in out
    assert sorted(p.name for p in tmp_path.iterdir()) == ["local"]


@pytest.mark.slow
def test_a_build_whose_bucket_server_stops_is_one_error_line_and_resumes_once_it_is_back(setup, tmp_path):
    from gcs_server import GCSServer

    server = GCSServer(tmp_path)  # its own: stopped part way
    try:
        env = jax_process_env(**server.environment())
        index = f"{server.make_bucket('stopping')}/index"
        command = [sys.executable, "-m", "unipr3d_jax.place_index", "build", "--images", str(setup / "walk1"),
                   "--index", index, "--checkpoint", str(setup / "model"), "--image-size", SIZE, "--batch-size", "1"]
        build = subprocess.Popen(command, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                 cwd=tmp_path)
        record = tmp_path / "data" / "stopping" / "index" / "pending.npy.progress.json"  # the server's own file
        deadline = time.monotonic() + 300
        while not (record.is_file() and json.loads(record.read_text())["done"] >= 2) and build.poll() is None and (
                time.monotonic() < deadline):
            time.sleep(0.02)
        server.stop()
        out, err = build.communicate(timeout=300)
        assert build.returncode == 1, out + err
        assert err.strip().splitlines()[-1].startswith(f"error: {index}/pending.npy"), err[-2000:]
        server.start()
        resumed = subprocess.run(command, env=env, capture_output=True, text=True, cwd=tmp_path)
        assert resumed.returncode == 0, resumed.stderr[-3000:]
        assert "of them described by an interrupted build" in resumed.stdout
    finally:
        server.stop()
    local = [tmp_path / "local" if part == index else part for part in command]  # the same program, never stopped
    assert subprocess.run(local, env=jax_process_env(), capture_output=True, cwd=tmp_path).returncode == 0
    stored = tmp_path / "data" / "stopping" / "index"  # the server keeps each object as a file of that name
    np.testing.assert_array_equal(read_index(stored)[1], read_index(tmp_path / "local")[1])


@pytest.mark.parametrize("killed_at", ["descriptors written", "index written", "old descriptors removed"])
def test_a_build_stopped_at_any_write_leaves_the_old_or_the_new_index(tmp_path, monkeypatch, killed_at):
    import unipr3d_jax.locations as locations
    import unipr3d_jax.place_index.storage as place_index

    identity = {"model": "m"}
    old = np.arange(6, dtype=np.float32).reshape(3, 2)
    place_index.write_index(tmp_path, identity, [{"item": [str(i)]} for i in range(3)], old, 0)
    new = np.concatenate([old, -np.ones((2, 2), np.float32)])
    replaced, real_replace = [], os.replace

    def replace(src, dst):
        if killed_at == "descriptors written" and not replaced:
            raise _Killed
        if killed_at == "index written" and len(replaced) == 1:
            raise _Killed
        replaced.append(dst)
        return real_replace(src, dst)

    def unlink(self, *args):
        raise _Killed

    monkeypatch.setattr(locations.os, "replace", replace)
    if killed_at == "old descriptors removed":
        monkeypatch.setattr(Path, "unlink", unlink)
    with pytest.raises(_Killed):
        place_index.write_index(tmp_path, identity, [{"item": [str(i)]} for i in range(5)], new, 1)
    monkeypatch.undo()
    meta, descriptors = place_index.read_index(tmp_path)
    expected = new if killed_at == "old descriptors removed" else old
    np.testing.assert_array_equal(descriptors, expected)
    assert len(meta["entries"]) == len(expected)


def test_an_index_whose_parts_disagree_is_refused(tmp_path):
    import unipr3d_jax.place_index.storage as place_index
    from unipr3d_jax.data.records import DatasetError

    place_index.write_index(tmp_path, {}, [{"item": ["a"]}, {"item": ["b"]}], np.zeros((2, 4), np.float32), 0)
    np.save(tmp_path / "descriptors-0.npy", np.zeros((3, 4), np.float32))
    with pytest.raises(DatasetError, match="holds 3 descriptors but index.json lists 2 items"):
        place_index.read_index(tmp_path)


def test_positions_come_from_at_format_names_when_no_csv_is_given(tmp_path):
    from unipr3d_jax.place_index.positions import positions_of

    names = [f"@{east}@{north}@33@U" + "@" * 11 + ".jpg" for east, north in (("500.50", "4000.25"), ("510", "4001"))]
    frames = [tmp_path / n for n in names]
    assert positions_of(frames, None) == {names[0]: (500.5, 4000.25), names[1]: (510.0, 4001.0)}
    assert positions_of([*frames, tmp_path / "plain.jpg"], None) == {}  # not every name carries a position
    (tmp_path / "p.csv").write_text(f"name,x,y\n{names[0]},1,2\n")
    assert positions_of(frames, str(tmp_path / "p.csv")) == {names[0]: (1.0, 2.0)}  # the CSV wins


def _pending_done(index: Path) -> int:
    try:
        return json.loads((index / "pending.npy.progress.json").read_text())["done"]
    except (OSError, ValueError):  # not written yet
        return 0


@pytest.mark.slow
@pytest.mark.parametrize("source, length", [("folder", 1), ("video", 3)])
def test_a_killed_build_resumes_to_the_index_of_a_build_never_stopped(setup, tmp_path, source, length):
    import cv2

    street = Street.random(300, 2)
    frames = [render(street, 2.0 * i, CONDITIONS["day"], (70, 112))[..., ::-1] for i in range(24)]
    if source == "folder":
        images = tmp_path / "walk"
        images.mkdir()
        for i, frame in enumerate(frames):
            cv2.imwrite(str(images / f"walk_{i:03d}.jpg"), frame)
    else:
        images = tmp_path / "walk.avi"
        video = cv2.VideoWriter(str(images), cv2.VideoWriter_fourcc(*"MJPG"), 10, (112, 70))
        for frame in frames:
            video.write(frame)
            video.write(frame)  # every second frame is kept (--video-stride 2)
        video.release()

    def command(index):
        return [sys.executable, "-m", "unipr3d_jax.place_index", "build", "--images", str(images), "--index",
                str(index), "--checkpoint", str(setup / "model"), "--image-size", SIZE, "--batch-size", "1",
                "--video-stride", "2", "--sequence-length", str(length)]

    one_device = jax_process_env()  # batches of 1: a batch per item
    straight = subprocess.run(command(tmp_path / "straight"), env=one_device, capture_output=True, text=True)
    assert straight.returncode == 0, straight.stderr[-3000:]
    killed = tmp_path / "killed"
    build = subprocess.Popen(command(killed), env=one_device, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    while _pending_done(killed) < 4 and build.poll() is None:
        time.sleep(0.005)
    build.kill()
    assert build.wait() == -signal.SIGKILL, "the build finished before it could be killed"
    kept = _pending_done(killed)
    items = 24 - length + 1
    assert 4 <= kept < items and not (killed / "index.json").exists()
    if source == "folder":  # a photo written again (the same bytes, a new modification time): described again
        photo = images / "walk_002.jpg"
        photo.write_bytes(photo.read_bytes())
    resumed = subprocess.run(command(killed), env=one_device, capture_output=True, text=True)
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    if source == "folder":
        assert (f"{killed / 'pending.npy'}: the unfinished build left there cannot be continued (config: "
                f"{killed / 'pending.npy'} was described earlier with other inputs or settings: image_files_sha256"
                in resumed.stderr)
        assert f"{killed}: {items} items ({items} added), descriptors" in resumed.stdout
    else:  # the video's frames are extracted again, into files left as they were
        assert (f"{killed}: {items} items ({items} added, {kept} of them described by an interrupted build)"
                in resumed.stdout)
    assert not (killed / "pending.npy").exists()
    (meta, got), (expected_meta, expected) = read_index(killed), read_index(tmp_path / "straight")
    assert [e["item"] for e in meta["entries"]] == [
        [p.replace(str(tmp_path / "straight"), str(killed)) for p in e["item"]] for e in expected_meta["entries"]]
    np.testing.assert_array_equal(got, expected)


KILL_AFTER_COMMIT = """
import os, signal, sys
import unipr3d_jax.place_index.build as build
from unipr3d_jax.place_index import main

def write_meta(*args, **kwargs):  # index.json replaced, then the process killed before its clean-up
    real_write_meta(*args, **kwargs)
    os.kill(os.getpid(), signal.SIGKILL)

real_write_meta, build.write_meta = build.write_meta, write_meta
sys.exit(main(sys.argv[1:]))
"""


@pytest.mark.slow
def test_a_build_killed_after_its_commit_adds_nothing_twice_and_pending_work_of_other_counts_is_removed(setup,
                                                                                                      tmp_path):
    index = tmp_path / "index"
    build = ["build", "--images", str(setup / "walk1"), "--index", str(index), "--checkpoint", str(setup / "model"),
             "--image-size", SIZE]
    killed = subprocess.run([sys.executable, "-c", KILL_AFTER_COMMIT, *build], env=jax_process_env(),
                            capture_output=True, text=True)
    assert killed.returncode == -signal.SIGKILL, killed.stderr[-3000:]
    assert (index / "pending.npy").exists() and len(read_index(index)[0]["entries"]) == 6
    for name in ("pending.process-0-of-2.npy", "pending.process-0-of-2.npy.progress.json"):
        (index / name).write_bytes(b"left by a build on two processes")
    again = subprocess.run([sys.executable, "-m", "unipr3d_jax.place_index", *build], env=jax_process_env(),
                           capture_output=True, text=True)
    assert again.returncode == 0, again.stderr[-3000:]
    assert (f"{index}: removed 2 file(s) of an unfinished build on another number of processes "
            "(pending.process-0-of-2.npy, pending.process-0-of-2.npy.progress.json); this build on 1 describes its "
            "items itself") in again.stderr
    assert again.stdout.strip().splitlines()[-1] == (
        f"{index}: these 6 items were added by the build stopped after it wrote index.json; nothing added (6 items)")
    assert sorted(p.name for p in index.iterdir()) == ["build.lock", "descriptors-0.npy", "index.json"]
    assert main(build) == 0 and len(read_index(index)[0]["entries"]) == 12  # a new build of them appends, as asked


@pytest.mark.slow
def test_a_build_over_a_read_that_never_returns_stops_naming_the_stall_timeout(setup, tmp_path):
    images = tmp_path / "images"
    images.mkdir()
    shutil.copy(setup / "walk1" / "walk1_000.jpg", images / "a.jpg")
    os.mkfifo(images / "b.jpg")  # opened for reading, it waits for a writer for ever, as a hung network mount does
    stalled = subprocess.run([sys.executable, "-m", "unipr3d_jax.place_index", "build", "--images", str(images),
                              "--index", str(tmp_path / "index"), "--checkpoint", str(setup / "model"),
                              "--image-size", SIZE, "--stall-timeout", "3"], env=jax_process_env(),
                             capture_output=True, text=True, timeout=300)
    assert stalled.returncode == 2
    assert stalled.stderr.strip().splitlines()[-1].startswith(
        "error: no batch came from the input pipeline in 3 s (--stall-timeout); it is read in this process")


@pytest.mark.slow
def test_query_flags_for_another_kind_of_index_and_a_damaged_index_file_are_one_error_line(setup, tmp_path, capsys):
    common = ["--images", str(setup / "walk1"), "--checkpoint", str(setup / "model")]
    assert main(["build", "--index", str(tmp_path / "exact"), *common, "--image-size", SIZE]) == 0
    assert main(["build", "--index", str(tmp_path / "ivf"), *common, "--image-size", SIZE, "--index-kind",
                 "ivf_flat", "--nlist", "2"]) == 0
    capsys.readouterr()
    for index, flag, has, tunes in (("exact", "--nprobe", "no approximate index (exact search)", "ivf_flat/ivf_pq"),
                                    ("ivf", "--ef-search", "an approximate index of kind ivf_flat", "hnsw")):
        assert main(["query", "--index", str(tmp_path / index), *common, flag, "4"]) == 1
        assert capsys.readouterr().err == (f"error: {flag}: {tmp_path / index} has {has}; the flag tunes {tunes} "
                                           "indexes only\n")
    approximate = tmp_path / "ivf" / "approximate-0.safetensors"
    built = approximate.read_bytes()
    start = 8 + int.from_bytes(built[:8], "little")  # after safetensors' header: faiss's own header
    last_value = len(built) - 4  # one float of the inverted lists: no header of faiss's would notice
    for damage in (lambda b: b[:start] + b"\xff" * 16 + b[start + 16:],
                   lambda b: b[:last_value] + np.float32(7.0).tobytes() + b[last_value + 4:]):
        approximate.write_bytes(damage(built))
        assert main(["query", "--index", str(tmp_path / "ivf"), *common]) == 1
        err = capsys.readouterr().err
        assert err == (f"error: {approximate}: a damaged approximate index file (its bytes differ from the sha256 "
                       "recorded when it was built); build the index again\n")


def test_a_compile_cache_that_cannot_be_made_is_one_error_line_before_any_work(tmp_path, capsys):
    taken = tmp_path / "a_file"
    taken.write_text("")
    assert main(["query", "--index", str(tmp_path / "no_index"), "--images", str(tmp_path / "no_images"),
                 "--compile-cache", str(taken)]) == 1
    err = capsys.readouterr().err
    assert err.startswith(f"error: --compile-cache: cannot create the compilation cache {taken}/") and err.count(
        "\n") == 1
