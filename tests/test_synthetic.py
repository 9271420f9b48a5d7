"""The generated street world: written in the real formats, read back by the real readers, and learnable."""

import cv2
import numpy as np

from unipr3d_jax.data.decode import load_image
from unipr3d_jax.data.gsv_cities import gsv_places
from unipr3d_jax.data.msls import msls_places, msls_training_set
from unipr3d_jax.data.synthetic import CONDITIONS, Street, main, render, write_gsv_cities, write_msls
from unipr3d_jax.data.vg_format import vg_places

SIZE = (42, 56)


def test_msls_world_loads_with_the_msls_readers(tmp_path):
    write_msls(tmp_path, cities=("trondheim", "cph"), frames=12, sequence_length=6, size_hw=SIZE)
    val = msls_places(tmp_path, ("cph",), length=5)
    assert len(val.database) == 4 and len(val.queries) == 4  # two 6-frame sequences: 2 windows each, per side
    assert all(p.size for p in val.positives)
    val.check_files()
    train = msls_training_set(tmp_path, ("trondheim",))
    assert len(train.places.queries) == 4
    night = msls_places(tmp_path, ("cph",), length=1)
    assert len(night.database) == len(night.queries) == 12


def test_gsv_world_loads_with_the_gsv_reader(tmp_path):
    write_gsv_cities(tmp_path, cities=("Bangkok", "London"), places=3, images_per_place=4, size_hw=SIZE)
    places = gsv_places(tmp_path, cities=("Bangkok", "London"))
    assert sorted(places) == [0, 1, 2, 100000, 100001, 100002]
    assert all(len(paths) == 4 for paths in places.values())


def _thumbnail(path):
    image = cv2.resize(load_image(path, SIZE), (10, 8), interpolation=cv2.INTER_AREA).ravel()
    image = image - image.mean()
    return image / np.linalg.norm(image)


def test_vg_world_is_learnable(tmp_path):
    """Even 10x8 thumbnails retrieve the right place across conditions far above chance."""
    assert main([str(tmp_path / "vg"), "--format", "vg", "--image-size", "42x56", "--workers", "1"]) == 0
    places = vg_places(tmp_path / "vg")
    database = np.stack([_thumbnail(places.root / p) for (p,) in places.database])
    queries = np.stack([_thumbnail(places.root / p) for (p,) in places.queries])
    nearest = np.argmax(queries @ database.T, axis=1)
    recall = np.mean([nearest[i] in p for i, p in enumerate(places.positives)])
    chance = np.mean([len(p) for p in places.positives]) / len(places.database)
    assert recall >= 0.6 and recall > 3 * chance
    assert main([str(tmp_path / "vg"), "--format", "vg"]) == 1  # an existing, non-empty output is refused


def test_conditions_change_appearance_but_not_geometry():
    street = Street.random(200, 0)
    day = render(street, 50, CONDITIONS["day"], SIZE).astype(float)
    night = render(street, 50, CONDITIONS["night"], SIZE).astype(float)
    moved = render(street, 90, CONDITIONS["day"], SIZE).astype(float)
    assert np.abs(day - night).mean() > 20  # a different condition looks different...
    edges = [cv2.Canny(im.astype(np.uint8), 30, 90) > 0 for im in (day, night, moved)]
    overlap = [np.logical_and(edges[0], e).sum() / edges[0].sum() for e in edges[1:]]
    assert overlap[0] > overlap[1]  # ...but keeps the same structure, unlike another place
