"""Every dataset reader on a tiny fake copy in its real format; expected items and ground truth are written out
by construction or computed by brute force over the fake metadata, not by the readers' code."""

import re
from pathlib import Path

import numpy as np
import pytest
import scipy.io

from fakes.datasets import msls_rows, vg_name, write_csv, write_jpeg, write_msls_folder
from unipr3d_jax.data import DatasetError, PlaceSet
from unipr3d_jax.data.gsv_cities import gsv_places, image_name
from unipr3d_jax.data.msls import msls_places
from unipr3d_jax.data.pittsburgh import pittsburgh
from unipr3d_jax.data.robotcar import robotcar_sequences
from unipr3d_jax.data.safe_npy import load_npy
from unipr3d_jax.data.salad_lists import LISTS, msls_val, nordland, nordland_positives, pitts30k_test, sped
from unipr3d_jax.data.vg_format import nordland_sequences, sf_xl, tokyo247


def brute_force_positives(db_xy, q_xy, radius):
    d = np.linalg.norm(np.asarray(q_xy, float)[:, None] - np.asarray(db_xy, float)[None], axis=-1)
    return [np.flatnonzero(row <= radius) for row in d]


def brute_force_lax(db_windows, q_windows, radius):
    """Windows given as lists of (x, y) frame positions."""
    return [np.asarray([j for j, dw in enumerate(db_windows)
                        if min(np.hypot(qx - dx, qy - dy) for qx, qy in qw for dx, dy in dw) <= radius])
            for qw in q_windows]


def line(x0, n, step=5.0, y=0.0):
    return [(x0 + step * i, y) for i in range(n)]


# ---------------------------------------------------------------------------------------------------- MSLS
CPH_DB = [("A", list(range(7)), line(0, 7)), ("B", [0, 1, 2, 4, 5, 6], line(100, 6)), ("C", [0, 1, 2], line(300, 3)),
          ("D", list(range(10, 15)), line(200, 5))]
CPH_Q = [("Q1", list(range(5)), line(40, 5)), ("Q2", list(range(5)), line(1000, 5)),
         ("Q3", list(range(5)), line(200, 5)), ("Q4", list(range(5, 10)), line(230, 5, y=10.0))]


@pytest.fixture(scope="module")
def msls_root(tmp_path_factory):
    root = tmp_path_factory.mktemp("msls")
    keys = {}
    keys["cph_db"] = write_msls_folder(root / "train_val/cph/database", msls_rows(CPH_DB, pano={0, 3}), seed=1)
    # Q3's centre frame (row 12) is not in the "all" subtask.
    keys["cph_q"] = write_msls_folder(root / "train_val/cph/query", msls_rows(CPH_Q, not_all={12}), seed=2)
    keys["sf_db"] = write_msls_folder(root / "train_val/sf/database",
                                      msls_rows([("E", list(range(5)), line(0, 5, y=5000.0))]), seed=3)
    keys["sf_q"] = write_msls_folder(root / "train_val/sf/query",
                                     msls_rows([("F", list(range(5)), line(0, 5, y=5010.0))]), seed=4)
    for side, seed in (("database", 5), ("query", 6)):
        write_msls_folder(root / f"test/miami/{side}", msls_rows([("G", list(range(6)), line(0, 6))]), seed,
                          with_positions=False)
    return root, keys


def test_msls_sequences(msls_root):
    root, keys = msls_root
    places = msls_places(root, ("cph", "sf"), length=5)

    def window(city_side, rows):  # anchor (centre) first, then time order
        folder = {"cph_db": "cph/database", "cph_q": "cph/query", "sf_db": "sf/database", "sf_q": "sf/query"}
        order = [rows[2], rows[0], rows[1], rows[3], rows[4]]
        return tuple(f"train_val/{folder[city_side]}/images/{keys[city_side][r]}.jpg" for r in order)

    # Database windows: A centred on row 2 (row 0 is a panorama but not the centre), A on row 3 is dropped (a
    # panorama centre), A on row 4, none in B (frame gap) or C (3 frames), D on row 18, then sf's E.
    assert places.database == (window("cph_db", range(0, 5)), window("cph_db", range(2, 7)),
                               window("cph_db", range(16, 21)), window("sf_db", range(5)))
    # Queries: Q2 has no database frame within 25 m and Q3's centre is outside the subtask: both dropped.
    assert places.queries == (window("cph_q", range(0, 5)), window("cph_q", range(15, 20)), window("sf_q", range(5)))
    db_xy = [line(0, 5), line(10, 5), line(200, 5), line(0, 5, y=5000.0)]
    q_xy = [line(40, 5), line(230, 5, y=10.0), line(0, 5, y=5010.0)]
    expected = brute_force_lax(db_xy, q_xy, 25.0)
    assert [p.tolist() for p in places.positives] == [e.tolist() for e in expected] == [[0, 1], [2], [3]]
    places.check_files()


def test_msls_single_images(msls_root):
    root, keys = msls_root
    places = msls_places(root, ("cph",), length=1)
    db_rows = msls_rows(CPH_DB, pano={0, 3})
    kept_db = [i for i, r in enumerate(db_rows) if not r["pano"]]
    assert places.database == tuple((f"train_val/cph/database/images/{keys['cph_db'][i]}.jpg",) for i in kept_db)
    q_rows = msls_rows(CPH_Q, not_all={12})
    positives = brute_force_positives([(db_rows[i]["x"], db_rows[i]["y"]) for i in kept_db],
                                      [(r["x"], r["y"]) for r in q_rows], 25.0)
    evaluated = [i for i, r in enumerate(q_rows) if r["all"] and positives[i].size]
    assert places.queries == tuple((f"train_val/cph/query/images/{keys['cph_q'][i]}.jpg",) for i in evaluated)
    assert [p.tolist() for p in places.positives] == [positives[i].tolist() for i in evaluated]


def test_msls_test_split_has_hidden_ground_truth(msls_root):
    root, _ = msls_root
    places = msls_places(root, ("miami",), split="test", length=5)
    assert places.positives is None and len(places.database) == len(places.queries) == 2


def test_msls_bad_folders(tmp_path):
    folder = tmp_path / "train_val/cph/database"
    keys = write_msls_folder(folder, msls_rows([("A", list(range(5)), line(0, 5))]), seed=7)
    write_msls_folder(tmp_path / "train_val/cph/query", msls_rows([("Q", list(range(5)), line(0, 5))]), seed=8)
    (folder / "images" / f"{keys[1]}.jpg").unlink()
    with pytest.raises(DatasetError, match=rf"images.*missing.*{keys[1]}"):
        msls_places(tmp_path, ("cph",))
    write_jpeg(folder / "images" / f"{keys[1]}.jpg", 0)
    text = (folder / "raw.csv").read_text().splitlines()
    (folder / "raw.csv").write_text("\n".join([text[0], text[2], text[1], *text[3:]]) + "\n")
    with pytest.raises(DatasetError, match=r"raw.csv: its keys differ"):
        msls_places(tmp_path, ("cph",))
    write_csv(folder / "raw.csv", ["key", "lon", "lat"], [[k, 0, 0] for k in keys], index=True)
    with pytest.raises(DatasetError, match=r"raw.csv: missing column\(s\) \['pano'\]"):
        msls_places(tmp_path, ("cph",))


# ----------------------------------------------------------------------------------- gmberton "@" format sets
TOKYO_DB = [(0.0, 0.0), (10.0, 0.0), (25.0, 0.0), (25.01, 0.0), (100.0, 100.0), (130.0, 100.0)]
TOKYO_Q = [(0.0, 0.0), (110.0, 100.0), (5000.0, 0.0)]


def _write_vg(folder, positions, seed):
    for i, (e, n) in enumerate(positions):
        write_jpeg(folder / f"sub{i % 2}" / vg_name(e, n, field7=f"pano{i}"), seed + i)


def test_tokyo247_keeps_queries_without_positives(tmp_path):
    _write_vg(tmp_path / "images/test/database", TOKYO_DB, 0)
    _write_vg(tmp_path / "images/test/queries", TOKYO_Q, 100)
    places = tokyo247(tmp_path)
    listed_db = [tuple(float(v) for v in p.split("/")[-1].split("@")[1:3]) for (p,) in places.database]
    listed_q = [tuple(float(v) for v in p.split("/")[-1].split("@")[1:3]) for (p,) in places.queries]
    assert sorted(listed_db) == sorted(TOKYO_DB) and len(listed_q) == 3
    expected = brute_force_positives(listed_db, listed_q, 25.0)
    assert [p.tolist() for p in places.positives] == [e.tolist() for e in expected]
    assert sorted(len(p) for p in places.positives) == [0, 2, 3]  # 25.0 m is inside, 25.01 m is not
    places.check_files()


def test_sf_xl_reads_the_database_listing_file(tmp_path):
    base = tmp_path / "processed/test"
    _write_vg(base / "database", TOKYO_DB, 0)
    for folder in ("queries_v1", "queries_night"):
        _write_vg(base / folder, TOKYO_Q, 100)
    listed = sorted(p.relative_to(base / "database").as_posix() for p in (base / "database").rglob("*.jpg"))[:4]
    (base / "database_images_paths.txt").write_text("\n".join(listed) + "\n")
    places = sf_xl(tmp_path, "queries_night")
    assert [p for (p,) in places.database] == [f"processed/test/database/{p}" for p in listed]
    with pytest.raises(ValueError, match="queries_v1"):
        sf_xl(tmp_path, "queries_v9")


def test_bad_vg_name(tmp_path):
    _write_vg(tmp_path / "images/test/database", TOKYO_DB, 0)
    _write_vg(tmp_path / "images/test/queries", TOKYO_Q, 100)
    write_jpeg(tmp_path / "images/test/queries/@1@2@.jpg", 0)
    with pytest.raises(DatasetError, match=r"@1@2@.jpg: expected 15 '@'"):
        tokyo247(tmp_path)


def test_nordland_sequences(tmp_path):
    frames = range(41)
    for side, seed in (("database", 0), ("queries", 100)):
        for n in frames:
            north = f"{n * 25 / 10.5:0=7.1f}"
            write_jpeg(tmp_path / f"images/test/{side}/@0@{north}@@@@@{n}@@@@@@@@.jpg", seed + n, (28, 28))
    places = nordland_sequences(tmp_path, radius=25.0)
    windows = [[(0.0, round(n * 25 / 10.5, 1)) for n in range(c - 2, c + 3)] for c in range(2, 39)]
    assert len(places.database) == len(places.queries) == 37
    expected = brute_force_lax(windows, windows, 25.0)
    assert [p.tolist() for p in places.positives] == [e.tolist() for e in expected]
    centre = 20 - 2  # the window centred on frame 20: positives centred on frames 6..34 (within 14 frames)
    assert places.positives[centre].tolist() == list(range(6 - 2, 34 - 2 + 1))
    assert places.queries[centre][0].endswith("@20@@@@@@@@.jpg")  # the centre frame leads
    tight = nordland_sequences(tmp_path, radius=5.0)
    assert tight.positives[centre].tolist() == list(range(14 - 2, 26 - 2 + 1))  # within 6 frames


def test_robotcar(tmp_path):
    def write(side, traversal, frames, positions, seed):
        for f, (northing, easting) in zip(frames, positions):
            write_jpeg(tmp_path / side / traversal / f"@{northing}@{easting}@2014-12-16-18-44-24@{f}@{seed + f}@.jpg",
                       seed + f)

    write("database", "a", range(8), [(2.0 * i, 0.0) for i in range(8)], 0)
    write("database", "b", [0, 1, 2, 4, 5, 6, 7, 8], [(500.0 + 2 * i, 0.0) for i in range(8)], 50)
    write("queries", "q", range(6), [(2.0 * i + 11.0, 1.0) for i in range(6)], 100)
    db_windows = [[(2.0 * i, 0.0) for i in range(c - 2, c + 3)] for c in range(2, 6)] + [
        [(500.0 + 2 * i, 0.0) for i in range(3, 8)]]
    q_windows = [[(2.0 * i + 11.0, 1.0) for i in range(c - 2, c + 3)] for c in range(2, 4)]
    for radius in (2.0, 25.0):
        places = robotcar_sequences(tmp_path, radius=radius)
        assert len(places.database) == 5
        expected = [e for e in brute_force_lax(db_windows, q_windows, radius) if e.size]
        assert [p.tolist() for p in places.positives] == [e.tolist() for e in expected]
    tight, loose = (robotcar_sequences(tmp_path, radius=r).positives for r in (2.0, 25.0))
    assert [p.tolist() for p in tight] == [[1, 2, 3], [2, 3]]
    assert [p.tolist() for p in loose] == [[0, 1, 2, 3], [0, 1, 2, 3]]


# ------------------------------------------------------------------------------------------------ Pittsburgh
def _write_pitts_mat(path, db, utm_db, queries, utm_q):
    fields = ["whichSet", "dbImage", "utmDb", "qImage", "utmQ", "numDb", "numQ", "posDistThr", "posDistSqThr",
              "nonTrivPosDistSqThr"]
    cell = lambda names: np.array([[n] for n in names], dtype=object)  # noqa: E731
    struct = np.empty((1, 1), dtype=[(f, object) for f in fields])
    struct[0, 0] = ("test", cell(db), np.asarray(utm_db).T, cell(queries), np.asarray(utm_q).T, len(db),
                    len(queries), 25.0, 625.0, 100.0)
    path.parent.mkdir(parents=True, exist_ok=True)
    scipy.io.savemat(path, {"dbStruct": struct})


def test_pittsburgh_mat(tmp_path):
    rng = np.random.default_rng(0)
    db = [f"00{i // 4}/00{i:04d}_pitch1_yaw{i % 12 + 1}.jpg" for i in range(12)]
    queries = [f"000/00{i:04d}_pitch2_yaw1.jpg" for i in range(5)]
    utm_db, utm_q = rng.uniform(0, 80, (12, 2)), rng.uniform(0, 80, (5, 2))
    _write_pitts_mat(tmp_path / "datasets/pitts30k_test.mat", db, utm_db, queries, utm_q)
    places = pittsburgh(tmp_path, "pitts30k_test")
    assert [p for (p,) in places.database] == db
    assert [p for (p,) in places.queries] == [f"queries_real/{q}" for q in queries]
    assert [p.tolist() for p in places.positives] == [e.tolist() for e in brute_force_positives(utm_db, utm_q, 25)]


def test_pitts30k_test_in_salad_order(tmp_path):
    db = [str(p) for p in np.load(LISTS / "Pittsburgh/pitts30k_test_dbImages.npy")]
    queries = [str(p) for p in np.load(LISTS / "Pittsburgh/pitts30k_test_qImages.npy")]
    assert (len(db), len(queries)) == (10000, 6816)
    rng = np.random.default_rng(1)
    order_db, order_q = rng.permutation(len(db)), rng.permutation(len(queries))  # the .mat need not share the order
    utm_db, utm_q = rng.uniform(0, 3000, (len(db), 2)), rng.uniform(0, 3000, (len(queries), 2))
    _write_pitts_mat(tmp_path / "datasets/pitts30k_test.mat", [db[i] for i in order_db], utm_db[order_db],
                     [q.removeprefix("queries_real/") for q in np.asarray(queries)[order_q]], utm_q[order_q])
    places = pitts30k_test(tmp_path)
    assert [p for (p,) in places.database] == db
    for i in (0, 17, 6815):
        assert places.positives[i].tolist() == np.flatnonzero(np.linalg.norm(utm_db - utm_q[i], axis=1) <= 25).tolist()


def test_msls_val_from_salads_lists(tmp_path):
    """SALAD's 740 evaluated queries over a regenerated database of the size its indices need (cph 12,558 rows,
    sf 6,305, with a panorama in cph that the regeneration must skip)."""
    for city, count, seed in (("cph", 12559, 21), ("sf", 6305, 22)):
        rows = msls_rows([(f"{city}-seq", list(range(count)), line(0, count))], pano={5} if city == "cph" else ())
        write_msls_folder(tmp_path / f"train_val/{city}/database", rows, seed, image_size=(8, 8))
    places = msls_val(tmp_path)
    shipped = np.load(LISTS / "msls_val/msls_val_pIdx.npy", allow_pickle=True)
    assert len(places.database) == 18863 and len(places.queries) == 740
    assert places.queries[0] == ("train_val/cph/query/images/1RKCGBAWsZbi5dj3vR2mlw.jpg",)
    assert all(a.tolist() == b.tolist() for a, b in zip(places.positives, shipped))
    assert places.database[12557][0].split("/")[1] == "cph" and places.database[12558][0].split("/")[1] == "sf"


# --------------------------------------------------------------------------------------- Nordland, SPED lists
def test_shipped_nordland_ground_truth_is_the_plus_minus_one_frame_rule():
    places = nordland("/data/nordland")
    assert (len(places.database), len(places.queries)) == (27592, 2760)
    assert places.database[10] == ("ref/0000010.jpg",) and places.queries[1] == ("query/0000001.jpg",)
    expected = [[j for j in (10 * i - 1, 10 * i, 10 * i + 1) if 0 <= j < 27592] for i in range(2760)]
    assert [p.tolist() for p in places.positives] == expected
    assert [p.tolist() for p in nordland_positives(2760, 27592)] == expected


def test_nordland_and_sped_from_raw_folders(tmp_path):
    for i in range(22):
        write_jpeg(tmp_path / "ref" / f"{i:07d}.jpg", i)
    for i in range(3):
        write_jpeg(tmp_path / "query" / f"{i:07d}.jpg", 100 + i)
    places = nordland(tmp_path, use_lists=False)
    assert [p.tolist() for p in places.positives] == [[0, 1], [9, 10, 11], [19, 20, 21]]
    places.check_files()
    for i in range(3, 22):
        (tmp_path / "ref" / f"{i:07d}.jpg").unlink()
    same = sped(tmp_path, use_lists=False)
    assert [p.tolist() for p in same.positives] == [[0], [1], [2]]
    shipped = sped("/data/sped")
    assert len(shipped.queries) == 607 and shipped.positives[606].tolist() == [606]


# --------------------------------------------------------------------------------------------- GSV-Cities
def test_gsv_cities(tmp_path):
    header = ["place_id", "year", "month", "northdeg", "city_id", "lat", "lon", "panoid"]
    rows = {"A": [], "PRS": []}
    for city, places in (("A", {7: 3, 8: 4, 130: 6}), ("PRS", {7: 5})):  # place 7 in both cities
        for place, count in places.items():
            for k in range(count):
                lat, lon = 51.4861 + 0.001 * k, -0.0895151 - 1e-7 * place
                rows[city].append([place, 2018, 4, 15 + k, city, repr(lat), repr(lon), f"pano{place:03d}{k:015d}xx"])
    expected = {}
    for index, (city, city_rows) in enumerate(rows.items()):
        write_csv(tmp_path / "Dataframes" / f"{city}.csv", header, city_rows)
        for place, year, month, north, city_id, lat, lon, pano in city_rows:
            name = image_name(city_id, place, year, month, north, float(lat), float(lon), pano)
            write_jpeg(tmp_path / "Images" / city_id / name, place + north)
            expected.setdefault(place + index * 100000, []).append(f"Images/{city_id}/{name}")
    assert image_name("London", 130, 2018, 4, 15, 51.4861, -0.0895151, "6jFjb3wGyCkcBfq4k559ag") == (
        "London_0000130_2018_04_015_51.4861_-0.0895151_6jFjb3wGyCkcBfq4k559ag.jpg")
    places = gsv_places(tmp_path, cities=("A", "PRS"))
    assert places == {k: v for k, v in expected.items() if len(v) >= 4}
    assert sorted(places) == [8, 130, 100007]  # place 7 of city A has only 3 images
    (tmp_path / "Images" / "A" / expected[8][0].split("/")[-1]).unlink()
    with pytest.raises(DatasetError, match="A.csv: row 3 names Images/A/A_0000008"):
        gsv_places(tmp_path, cities=("A", "PRS"))


# ----------------------------------------------------------------------------------------- untrusted lists
class _RunsCode:
    def __reduce__(self):
        return (print, ("pwned",))


def test_crafted_list_file_is_refused(tmp_path, capsys):
    path = tmp_path / "evil_gt.npy"
    np.save(path, np.array([_RunsCode()], dtype=object), allow_pickle=True)
    with pytest.raises(DatasetError, match="refusing to load builtins.print"):
        load_npy(path)
    assert "pwned" not in capsys.readouterr().out
    np.save(path, np.array([np.arange(3), np.arange(2)], dtype=object), allow_pickle=True)
    assert [a.tolist() for a in load_npy(path)] == [[0, 1, 2], [0, 1]]


def test_place_set_checks(tmp_path):
    write_jpeg(tmp_path / "db.jpg", 0)
    with pytest.raises(DatasetError, match=r"outside \[0, 1\)"):
        PlaceSet("x", tmp_path, (("db.jpg",),), (("q.jpg",),), (np.array([1]),))
    places = PlaceSet("x", tmp_path, (("db.jpg",),), (("../q.jpg",), ("q.jpg",)), (np.array([0]), np.array([0])))
    with pytest.raises(DatasetError, match=r"2 image\(s\).*\.\./q.jpg \(outside.*q.jpg \(missing\)"):
        places.check_files()
    # A link inside the root to another disk is followed.
    write_jpeg(tmp_path.parent / f"{tmp_path.name}_elsewhere.jpg", 1)
    (tmp_path / "linked.jpg").symlink_to(tmp_path.parent / f"{tmp_path.name}_elsewhere.jpg")
    PlaceSet("x", tmp_path, (("db.jpg",),), (("linked.jpg",),), (np.array([0]),)).check_files()


@pytest.mark.parametrize("change, named", [
    (dict(utm_q=[[np.nan, 1.0]]), "'utmQ' is malformed (expected 2 x N finite"),
    (dict(queries=["../../../etc/x.jpg"]), "(qImage): row 0 names 'queries_real/"),
])
def test_a_malformed_pittsburgh_struct_is_refused_naming_the_field(tmp_path, change, named):
    values = dict(db=["000/0000_pitch1_yaw1.jpg"], utm_db=[[0.0, 0.0]], queries=["000/q.jpg"], utm_q=[[1.0, 1.0]])
    values.update(change)
    _write_pitts_mat(tmp_path / "datasets/pitts30k_test.mat", **values)
    with pytest.raises(DatasetError, match=re.escape(named)):
        pittsburgh(tmp_path, "pitts30k_test")


def test_own_folders_read_every_decodable_format_and_name_what_they_leave_out(tmp_path, caplog):
    from unipr3d_jax.data.decode import load_image
    from unipr3d_jax.data.vg_format import own_folders

    for i, suffix in enumerate((".jpg", ".png", ".bmp", ".webp", ".tiff")):
        write_jpeg(tmp_path / "database" / vg_name(100.0 + i, 50.0).replace(".jpg", suffix), i)
    write_jpeg(tmp_path / "queries" / vg_name(101.0, 50.0).replace(".jpg", ".webp"), 9)
    (tmp_path / "database" / "notes.txt").write_text("not an image")
    with caplog.at_level("WARNING"):
        places = own_folders(tmp_path / "database", tmp_path / "queries")
    assert sorted(Path(item[0]).suffix for item in places.database) == [".bmp", ".jpg", ".png", ".tiff", ".webp"]
    assert "5 images; left out files of other kinds: 1 .txt" in caplog.text
    image = load_image(places.root / places.queries[0][0], (28, 28))
    assert image.shape == (28, 28, 3) and image.std() > 0
    (tmp_path / "only_notes").mkdir()
    (tmp_path / "only_notes" / "a.txt").write_text("")
    with pytest.raises(DatasetError, match=r"no .jpg/.jpeg/.png/.bmp/.webp/.tif/.tiff images \(only 1 .txt\)"):
        own_folders(tmp_path / "only_notes", tmp_path / "queries")
