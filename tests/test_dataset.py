import json
import os

import numpy as np
import pytest
from conftest import colour_frames, frame_from_colour

from dreamnav_jax.errors import DataError
from dreamnav_jax.pairuav import dataset, geometry, image_files, scan, splits
from dreamnav_jax.synth import layout


def test_round_trip_labelled(full_root):
    index = dataset.load_index(full_root, "train", progress=False)
    assert len(index) == 3 * 2916 and index.labelled
    assert index.buildings.tolist() == ["0001", "0002", "0003"]
    assert len(index.images) == 3 * 54
    # labels read back are the closed form of the frames named in the files
    h, r = geometry.pair_label(index.frame_a.astype(int), index.frame_b.astype(int))
    np.testing.assert_array_equal(index.heading_deg, h)
    np.testing.assert_array_equal(index.range_m, r)
    # the sorted file order: building, then AA_BB
    first = [index.json_path(i).relative_to(full_root).as_posix() for i in (0, 1, 54)]
    assert first == ["train/0001/01_01.json", "train/0001/01_02.json", "train/0001/02_01.json"]
    record = json.loads(index.json_path(1).read_text())
    assert record == {"image_a": "0001/image-01.jpeg", "image_b": "0001/image-02.jpeg", "heading_num": 16, "range_num": -2}
    assert index.image_path(index.image_b[1]) == full_root / "train_tour/0001/image-02.jpeg"
    assert len(set(index.keys.tolist())) == len(index)
    image = image_files.load_image(index.image_path(0))
    assert image.shape == (16, 16, 3) and image.dtype == np.uint8


def test_masked_test_layout_order_and_key(full_root):
    index = dataset.load_index(full_root, "test", progress=False)
    assert len(index) == 2 * 2916 and not index.labelled
    assert np.all(index.frame_a == 0)  # names are masked
    names = [p.name for p in (full_root / "test_tour").iterdir()]
    assert len(names) == 108 and all(len(n) == len("abcdefghijkl.webp") for n in names)
    # sorted by (group, id) as integers, whatever the file system order
    ids = index.pair_name.astype(int)
    assert np.all(np.diff(ids) > 0)
    gt, source_frame = dataset.load_labels(index)
    # the key belongs to the same rows: decode a few source and target images and compare frames
    for i in np.random.default_rng(0).choice(len(index), 20, replace=False):
        fa = frame_from_colour(image_files.load_image(index.image_path(index.image_a[i])))
        fb = frame_from_colour(image_files.load_image(index.image_path(index.image_b[i])))
        assert fa == source_frame[i]
        assert tuple(gt[i]) == tuple(map(float, geometry.pair_label(fa, fb)))


def test_natural_order_of_groups(tmp_path):
    buildings = [(f"b{k}", colour_frames([1, 2])) for k in range(11)]
    layout.write_masked_test(tmp_path, buildings, seed=1)
    index = dataset.load_index(tmp_path, "test", progress=False)
    assert index.buildings.tolist() == [str(k) for k in range(1, 12)]  # 2 before 10
    assert np.all(np.diff(index.building) >= 0)
    with pytest.raises(FileExistsError, match="exists already"):
        layout.write_masked_test(tmp_path, buildings, seed=1)


def test_index_cache_is_reused_and_invalidated(small_root, monkeypatch):
    first = dataset.load_index(small_root, "train", progress=False)
    assert dataset.index_cache_path(small_root, "train") == small_root / ".dreamnav" / "index-train.npz"
    assert dataset.index_cache_path(small_root, "train").is_file()

    def no_scan(*a, **k):
        raise AssertionError("parsed the pair files again although nothing changed")

    with monkeypatch.context() as m:
        m.setattr(dataset, "scan_split", no_scan)
        again = dataset.load_index(small_root, "train", progress=False)
    np.testing.assert_array_equal(again.heading_deg, first.heading_deg)
    assert again.images.tolist() == first.images.tolist()

    # a new pair file changes the folder, so the index is rebuilt
    extra = {"image_a": "0001/image-01.jpeg", "image_b": "0001/image-01.jpeg", "heading_num": 0, "range_num": 0}
    (small_root / "train" / "0001" / "zz_extra.json").write_text(json.dumps(extra))
    assert len(dataset.load_index(small_root, "train", progress=False)) == len(first) + 1

    # a corrupt cache is rebuilt, not trusted
    dataset.index_cache_path(small_root, "train").write_bytes(b"not an npz")
    assert len(dataset.load_index(small_root, "train", progress=False)) == len(first) + 1


def test_read_only_root_caches_in_user_cache(small_root, tmp_path_factory, monkeypatch):
    cache_home = tmp_path_factory.mktemp("cache_home")
    monkeypatch.setenv("XDG_CACHE_HOME", str(cache_home))
    monkeypatch.setattr(dataset.os, "access", lambda path, mode: False)  # we run as root: fake read-only
    path = dataset.index_cache_path(small_root, "train")
    assert cache_home in path.parents
    dataset.load_index(small_root, "train", progress=False)
    assert path.is_file()
    monkeypatch.setenv("HOME", str(cache_home / "home"))
    for ignored in ("", "relative/cache"):  # the XDG spec: empty or relative values are ignored
        monkeypatch.setenv("XDG_CACHE_HOME", ignored)
        assert dataset.index_cache_path(small_root, "train").parents[2] == cache_home / "home" / ".cache"


def test_split_by_building(full_root):
    index = dataset.load_index(full_root, "train", progress=False)
    train, val = splits.split_by_building(index, val_buildings=1)
    assert val.building_names() == ["0003"]  # the last buildings, as common practice holds out
    assert train.building_names() == ["0001", "0002"]
    assert len(train) + len(val) == len(index)
    _, val_a = splits.split_by_building(index, val_buildings=1, seed=3)
    _, val_b = splits.split_by_building(index, val_buildings=1, seed=3)
    assert val_a.building_names() == val_b.building_names()
    for bad in (0, 3):
        with pytest.raises(DataError, match="val_buildings"):
            splits.split_by_building(index, val_buildings=bad)
    assert len(index.select_buildings(["0002"])) == 2916
    with pytest.raises(DataError, match="nope"):
        index.select_buildings(["nope"])


def test_interrupted_write_leaves_nothing(tmp_path, monkeypatch):
    calls = []

    def failing_write(path, rgb, quality=95):
        calls.append(path)
        if len(calls) == 2:
            raise OSError("disk full")
        path.write_bytes(b"x")

    monkeypatch.setattr(layout, "write_image", failing_write)
    with pytest.raises(OSError, match="disk full"):
        layout.write_building(tmp_path, "train", "0001", colour_frames([1, 2, 3]))
    assert list((tmp_path / "train_tour").iterdir()) == []
    assert not layout.building_complete(tmp_path, "train", "0001")


def test_write_building_refuses_to_overwrite(small_root):
    assert layout.building_complete(small_root, "train", "0001")
    with pytest.raises(FileExistsError):
        layout.write_building(small_root, "train", "0001", colour_frames([1]))


@pytest.mark.parametrize("path,clean", [
    ("0893/image-51.jpeg", "0893/image-51.jpeg"),
    ("./0893/image-51.jpeg", "0893/image-51.jpeg"),
    ("0893\\image-51.jpeg", "0893/image-51.jpeg"),
    ("a/../b.webp", "b.webp"),
    ("../0893/image-51.jpeg", None),
    ("a/../../b.webp", None),
    ("/etc/passwd", None),
    ("C:/data/x.jpeg", None),
])
def test_clean_relative_path(path, clean):
    assert scan.clean_relative_path(path) == clean


def test_frame_of():
    assert scan.frame_of("0001/image-07.jpeg") == 7
    assert scan.frame_of("image-54.webp") == 54
    assert scan.frame_of("image-55.jpeg") == 0
    assert scan.frame_of("Xk3j9aLq2mZp.webp") == 0


def test_load_image_errors(tmp_path):
    with pytest.raises(DataError, match="does not exist"):
        image_files.load_image(tmp_path / "missing.jpeg")
    (tmp_path / "bad.jpeg").write_bytes(b"garbage")
    with pytest.raises(DataError, match="bad.jpeg.*cannot be decoded"):
        image_files.load_image(tmp_path / "bad.jpeg")


def test_missing_root_and_split(tmp_path):
    with pytest.raises(DataError, match="does not exist"):
        dataset.load_index(tmp_path / "nowhere", "train")
    with pytest.raises(DataError, match="no folder train/"):
        dataset.load_index(tmp_path, "train")


def test_parallel_scan_matches_serial(full_root, monkeypatch):
    serial, _ = dataset.scan_split(full_root, "train", progress=False)
    monkeypatch.setattr(scan, "_PARALLEL_MIN_FILES", 1)
    monkeypatch.setattr(os, "cpu_count", lambda: 2)
    parallel, _ = dataset.scan_split(full_root, "train", progress=False)
    for field in dataset.PairIndex._PAIR_FIELDS:
        np.testing.assert_array_equal(getattr(parallel, field), getattr(serial, field))
