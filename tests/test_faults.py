"""Faults and bad input (issue 14): each planted fault ends in a clear error naming the file or argument, or in a
recovery that says what it did, and leaves nothing half-written."""

import json
import os
import stat
import subprocess
import sys

import jax.numpy as jnp
import numpy as np
import pytest
from conftest import colour_frames

from dreamnav_jax import checkpoints, fileio, run_log, training
from dreamnav_jax import config as config_lib
from dreamnav_jax.cli import main
from dreamnav_jax.errors import UserError
from dreamnav_jax.pairuav import dataset, image_files, predictions
from dreamnav_jax.synth import layout


def strict_json(line: str):
    def refuse(token):
        raise AssertionError(f"non-standard JSON token {token} in log.jsonl")
    return json.loads(line, parse_constant=refuse)


def _fit(tmp_path, losses, *, checkpoint_every=2):
    """`training.fit` on a one-number state whose step `i` (1-based) reports `losses[i - 1]`."""
    manager = checkpoints.checkpoint_manager(tmp_path)

    def step(state, batch, i):
        return {"params": {"w": state["params"]["w"] + 1.0}}, {"loss": jnp.float32(losses[i]),
                                                                "grad_norm": jnp.float32(1.0)}

    batches = iter([{}] * len(losses))
    return manager, training.fit({"params": {"w": jnp.zeros(())}}, step, batches, start=0, steps=len(losses), batch_size=1,
                                 log_every=1, eval_every=1, checkpoint_every=checkpoint_every,
                                 validate=lambda s: {"val": float(s["params"]["w"])}, manager=manager,
                                 log_path=tmp_path / "log.jsonl", desc="test", progress=False)


def test_a_non_finite_loss_stops_training_and_keeps_the_last_finite_checkpoint(tmp_path):
    with pytest.raises(training.NonFiniteError, match=r"step 3: loss = nan; training stopped before saving it "
                                                      r"\(the newest checkpoint, step 2, is kept"):
        _fit(tmp_path, [0.5, 0.4, float("nan"), 0.3])
    manager = checkpoints.checkpoint_manager(tmp_path)
    assert manager.all_steps() == [2]
    restored, step = checkpoints.restore_latest(manager, {"params": {"w": jnp.zeros(())}})
    assert step == 2 and float(restored["params"]["w"]) == 2.0
    lines = (tmp_path / "log.jsonl").read_text().splitlines()
    assert [strict_json(line)["step"] for line in lines] == [1, 1, 2, 2]  # train and val records, none of step 3
    with pytest.raises(training.NonFiniteError, match="step 1: loss = inf; .*no checkpoint was written yet"):
        _fit(tmp_path / "fresh", [float("inf")])


def test_the_log_holds_strict_json_and_a_torn_last_line_does_not_stop_a_resume(tmp_path):
    log = tmp_path / "log.jsonl"
    run_log.append_log(log, {"kind": "val", "step": 2, "psnr_db": float("nan"), "ssim": 0.5})
    record = strict_json(log.read_text().splitlines()[0])
    assert record["psnr_db"] is None and record["non_finite"] == ["psnr_db"] and record["ssim"] == 0.5
    with open(log, "a") as f:
        f.write('{"kind": "train", "step": 3, "lo')  # killed while writing
    assert [r["step"] for r in run_log.read_log(log)] == [2]
    run_log.truncate_log(log, 2)  # what a resume does first
    assert log.read_text().endswith("\n") and [r["step"] for r in run_log.read_log(log)] == [2]


def test_a_run_folder_held_by_a_live_process_is_refused_with_its_pid(tmp_path):
    folder = tmp_path / "run"
    folder.mkdir()
    holder = subprocess.Popen([sys.executable, "-c", "import sys, time; from dreamnav_jax import fileio; "
                               f"fileio.lock_folder({str(folder)!r}, 'the workdir'); print('held', flush=True); "
                               "time.sleep(60)"], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(UserError, match=rf"the workdir {folder} is in use by process {holder.pid} "):
            fileio.lock_folder(folder, "the workdir")
    finally:
        holder.kill()
        holder.wait()
    assert (folder / fileio.LOCK_NAME).exists()  # a dead process's lock file stays, and blocks nothing
    fileio.lock_folder(folder, "the workdir")
    fileio.lock_folder(folder, "the workdir")  # the holder may lock again
    assert (folder / fileio.LOCK_NAME).read_text().strip() == str(os.getpid())


def test_an_unwritable_output_folder_is_refused_before_work_starts(tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    with pytest.raises(UserError, match=rf"the workdir {blocker}/run is not writable"):
        training.open_run(object(), blocker / "run", ())
    if os.path.isdir("/proc/self"):  # a read-only file system, even for root
        with pytest.raises(UserError, match="the output folder /proc/self/dreamnav is not writable"):
            fileio.writable_folder("/proc/self/dreamnav", "the output folder")


@pytest.mark.parametrize("name", ["../x", "a/b", "..", "", "x\\y"])
def test_names_that_could_reach_outside_their_folder_are_refused(small_root, tmp_path, name):
    with pytest.raises(UserError, match="is not a plain name"):
        dataset.load_index(small_root, name, progress=False)
    with pytest.raises(UserError, match="is not a plain name"):
        layout.write_building(tmp_path, name, "0001", colour_frames([1, 2]))
    experiment = tmp_path / "exp.py"
    experiment.write_text("from dreamnav_jax.refine.autoencoder import VAETrainConfig\n"
                          f"def get_config():\n    return VAETrainConfig(name={name!r}, data_root='/d')\n")
    with pytest.raises(UserError, match=r"exp.py: name .* is not a plain name"):
        config_lib.load_experiment(experiment)
    assert not any(p.name == "x" for p in tmp_path.parent.iterdir())


def test_written_folders_follow_the_umask_and_orphaned_partials_are_removed(tmp_path):
    with fileio.atomic_path(tmp_path / "building", is_dir=True) as tmp:
        (tmp / "f").write_text("x")
    mode = stat.S_IMODE((tmp_path / "building").stat().st_mode)
    assert mode == 0o777 & ~fileio._umask()  # not mkdtemp's 0700
    orphan = tmp_path / ".0001.partial-abc123"
    orphan.mkdir()
    (orphan / "frame.jpeg").write_bytes(b"half")
    (tmp_path / ".scene.json.partial-xyz").write_text("{")
    removed = fileio.remove_orphaned_partials(tmp_path)
    assert [p.name for p in removed] == [".0001.partial-abc123", ".scene.json.partial-xyz"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["building"]


def test_synth_refuses_bad_arguments_in_words(tmp_path, capsys):
    assert main(["synth", "--out", str(tmp_path / "d"), "--buildings", "1", "--supersample", "0", "--quiet"]) == 2
    assert "--supersample must be at least 1" in capsys.readouterr().err
    assert main(["synth", "--out", str(tmp_path / "d"), "--buildings", "1", "--split", "../x", "--quiet"]) == 2
    assert "--split '../x' is not a plain name" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


def _predictions(tmp_path, index, *, heading=None, extra=0, split=None):
    n = len(index)
    keys = np.concatenate([index.keys, np.array([f"9999/{i}".encode() for i in range(extra)], dtype=index.keys.dtype)])
    h = np.zeros(n + extra, np.float32) if heading is None else heading
    path = tmp_path / "pred.npz"
    np.savez(path, heading_deg=h, range_m=np.zeros(n + extra, np.float32), keys=keys,
             split=np.str_(split or index.split))
    return path


def test_predictions_files_with_nan_extra_rows_another_split_or_garbage_are_errors(small_root, tmp_path, capsys):
    index = dataset.load_index(small_root, "train", progress=False)
    score = ["score", "--data", str(small_root), "--split", "train", "--quiet", "--pred"]
    heading = np.zeros(len(index), np.float32)
    heading[4] = np.nan
    assert main(score + [str(_predictions(tmp_path, index, heading=heading))]) == 2
    assert f"1 of the {len(index)} predictions are not finite" in capsys.readouterr().err
    assert main(score + [str(_predictions(tmp_path, index, extra=3))]) == 2
    assert "3 prediction(s) for pairs that are not in train (first: '9999/0'); remove them, or pass --extra-rows warn" \
        in capsys.readouterr().err
    assert main(score + [str(_predictions(tmp_path, index, extra=3)), "--extra-rows", "warn"]) == 0
    assert "warning: " in capsys.readouterr().err
    assert main(score + [str(_predictions(tmp_path, index, split="test"))]) == 2
    assert "made for split 'test', not 'train'" in capsys.readouterr().err
    for content in (b"", b"garbage, not a zip"):
        (tmp_path / "bad.npz").write_bytes(content)
        assert main(score + [str(tmp_path / "bad.npz")]) == 2
        assert "bad.npz" in capsys.readouterr().err
    with pytest.raises(UserError, match="made for split"):
        predictions.align(predictions.load_predictions(_predictions(tmp_path, index, split="val")), index)


@pytest.mark.parametrize("fault", ["empty_metadata", "truncated_data", "missing_item"])
def test_a_damaged_newest_checkpoint_falls_back_to_the_newest_intact_one(tmp_path, fault, capsys):
    import shutil

    _fit(tmp_path, [0.5, 0.4, 0.3, 0.2])  # checkpoints at steps 2 and 4
    item = tmp_path / "checkpoints" / "4" / "params"
    if fault == "empty_metadata":
        (item / "_METADATA").write_bytes(b"")
    elif fault == "truncated_data":
        for f in [p for p in item.rglob("*") if p.is_file() and p.parent.name == "d"]:
            f.write_bytes(f.read_bytes()[: f.stat().st_size * 6 // 10])
    else:
        shutil.rmtree(item)
    manager = checkpoints.checkpoint_manager(tmp_path)
    restored, step = checkpoints.restore_latest(manager, {"params": {"w": jnp.zeros(())}})
    assert step == 2 and float(restored["params"]["w"]) == 2.0
    out, err = capsys.readouterr()
    assert "the checkpoint of step 4 cannot be read" in err and "restored step 2 instead" in err
    assert len(err.strip().splitlines()) == 1 and out == ""  # one line, and none on stdout (predict --json's)
    assert (tmp_path / "checkpoints-damaged" / "4").is_dir() and manager.all_steps() == [2]  # kept, out of the way
    checkpoints.save_checkpoint(manager, 4, {"params": {"w": jnp.full((), 9.0)}})  # the resumed run saves step 4 again
    manager.wait_until_finished()
    assert float(checkpoints.restore_latest(manager, {"params": {"w": jnp.zeros(())}})[0]["params"]["w"]) == 9.0

    (tmp_path / "checkpoints" / "4" / "params" / "_METADATA").write_bytes(b"")
    (tmp_path / "checkpoints" / "2" / "params" / "_METADATA").write_bytes(b"")
    with pytest.raises(UserError, match="the checkpoint of step 4 in .* cannot be read"):
        checkpoints.restore_latest(checkpoints.checkpoint_manager(tmp_path), {"params": {"w": jnp.zeros(())}})


@pytest.mark.parametrize("suffix", [".jpeg", ".png", ".webp"])
def test_a_truncated_image_is_caught_by_the_loader_and_check_data(tmp_path, suffix, capsys):
    layout.write_building(tmp_path, "train", "0001", colour_frames([1, 2, 3], size_px=32), ext=suffix)
    image = next((tmp_path / "train_tour").rglob(f"*{suffix}"))
    assert image_files.image_truncation(image) is None
    data = image.read_bytes()
    image.write_bytes(data[: len(data) * 6 // 10])
    assert image_files.image_truncation(image)
    with pytest.raises(UserError, match=rf"image {image} is cut short"):
        image_files.load_image(image)
    assert main(["check-data", str(tmp_path), "--quiet"]) != 0
    assert "is cut short" in capsys.readouterr().out


def test_jpeg_bytes_after_the_end_marker_are_not_a_truncation(tmp_path):
    layout.write_building(tmp_path, "train", "0001", colour_frames([1, 2], size_px=32))
    image = next((tmp_path / "train_tour").rglob("*.jpeg"))
    image.write_bytes(image.read_bytes() + b"\x00" * 10 + b"trailing metadata of some camera" * 4)
    assert image_files.image_truncation(image) is None and image_files.load_image(image).shape == (32, 32, 3)


def plant(path, damage: bytes) -> None:
    """Replaces a cache file by damaged bytes under a new inode (rewriting it in place would pull the pages from
    under this process's own memory maps of it, a SIGBUS no real fault sends)."""
    path.unlink()
    path.write_bytes(damage)


def test_caches_are_rebuilt_when_damaged_or_when_an_image_is_edited_in_place(small_root, capsys):
    from dreamnav_jax.data import features as features_lib
    from dreamnav_jax.data import images as images_lib

    index = dataset.load_index(small_root, "train", progress=False)
    cached = np.array(images_lib.image_cache(index, 16, progress=False))
    path = images_lib.image_cache_path(index, 16)
    # an image edited in place: same name, new content (and size or time)
    image = index.image_path(0)
    image_files.write_image(image, np.full((16, 16, 3), 7, np.uint8))
    later = os.stat(image).st_mtime_ns + 10**9
    os.utime(image, ns=(later, later))
    fresh = np.array(images_lib.image_cache(index, 16, progress=False))
    assert not np.array_equal(fresh[0], cached[0]) and np.array_equal(fresh[1:], cached[1:])
    for damage in (b"", path.read_bytes()[:200]):
        plant(path, damage)
        again = np.array(images_lib.image_cache(index, 16, progress=False))
        assert np.array_equal(again, fresh)
        assert "cannot be read" in capsys.readouterr().out
    config = features_lib.FeatureConfig(max_keypoints=16)
    features = features_lib.load_features(index, config, progress=False)
    feature_path = features_lib.features_cache_path(index, config)
    for damage in (b"", b"garbage", feature_path.read_bytes()[:100]):
        plant(feature_path, damage)
        again = features_lib.load_features(index, config, progress=False)
        assert np.array_equal(again.valid, features.valid)
        assert "cannot be read" in capsys.readouterr().out
    # --rebuild (features, index, train-world) builds each cache again even when it looks current
    for cache, build in ((path, lambda: images_lib.image_cache(index, 16, progress=False, rebuild=True)),
                         (feature_path, lambda: features_lib.load_features(index, config, progress=False, rebuild=True)),
                         (dataset.index_cache_path(small_root, "train"),
                          lambda: dataset.load_index(small_root, "train", progress=False, rebuild=True))):
        before = cache.stat().st_mtime_ns
        build()
        assert cache.stat().st_mtime_ns > before, cache


def test_a_damaged_or_escaping_index_cache_is_rebuilt(small_root, capsys):
    index = dataset.load_index(small_root, "train", progress=False)
    cache = dataset.index_cache_path(small_root, "train")
    for damage in (b"", b"garbage", cache.read_bytes()[:150]):
        plant(cache, damage)
        again = dataset.load_index(small_root, "train", progress=False)
        assert np.array_equal(again.keys, index.keys)
        assert "building it again" in capsys.readouterr().out
    with np.load(cache) as z:
        fields = dict(z)
    fields["images"] = np.array(["../../etc/passwd"] + fields["images"].tolist()[1:])
    with open(cache, "wb") as f:
        np.savez(f, **fields)
    again = dataset.load_index(small_root, "train", progress=False)
    assert "holds paths outside the split" in capsys.readouterr().out
    assert again.images.tolist() == index.images.tolist()


@pytest.mark.parametrize("body, message", [
    ("VAETrainConfig(name='v', data_root='/d', stepz=3)", r"get_config\(\) failed: TypeError: .*unexpected keyword argument 'stepz'"),
    ("VAETrainConfig(name='v', data_root='/d', steps='60')", r"steps='60' \(a str\) is not allowed: it must be an integer"),
    ("VAETrainConfig(name='v', data_root='/d', batch_size=8.5)", r"batch_size=8.5 \(a float\) is not allowed: it must be an integer"),
    ("VAETrainConfig(name='v', data_root='/d', vae=VAEConfig(block_out_channels=[8, 16], norm_num_groups=4))",
     r"VAEConfig: block_out_channels=\[8, 16\] \(a list\) is not allowed: it must be a tuple"),
    ("VAETrainConfig(name='v', data_root='/d', learning_rate=0.0)", r"learning_rate=0.0 is not allowed: it must be greater than 0"),
    ("VAETrainConfig(name='v', data_root='/d', eval_every=0)", r"eval_every=0 is not allowed: it must be at least 1"),
    ("VAETrainConfig(name='v', data_root='/d', grad_clip=float('nan'))", r"grad_clip=nan is not allowed: it must be greater than 0"),
    ("{'name': 'v'}", r"get_config\(\) returned a dict, not a config"),
])
def test_a_bad_config_is_refused_at_load_naming_the_field(tmp_path, body, message):
    experiment = tmp_path / "exp.py"
    experiment.write_text("from dreamnav_jax.models.vae import VAEConfig\n"
                          "from dreamnav_jax.refine.autoencoder import VAETrainConfig\n"
                          f"def get_config():\n    return {body}\n")
    with pytest.raises(UserError, match=message):
        config_lib.load_experiment(experiment)


def test_range_checks_reach_nested_configs_and_overrides():
    with pytest.raises(UserError, match=r"features.max_keypoints=-1 is not allowed: it must be at least 1"):
        config_lib.load_experiment("experiments/synth_demo.py", overrides=["features.max_keypoints=-1"])
    with pytest.raises(UserError, match=r"overrides of coarse.cues .*CueConfig: tau=1.5 is not allowed: it must be from 0 to 1"):
        config_lib.load_experiment("experiments/synth_demo.py", overrides=["coarse.cues.tau=1.5"])
    with pytest.raises(UserError, match=r"override steps='60': needs a int like the current 1600"):
        config_lib.load_experiment("experiments/synth_demo.py", overrides=["steps='60'"])
    for path in sorted(os.listdir("experiments")):  # every shipped experiment passes
        if path.endswith(".py"):
            config_lib.load_experiment(f"experiments/{path}")


def test_symlinked_pair_and_tour_folders_are_followed_and_links_out_of_the_root_reported(tmp_path, capsys):
    elsewhere = tmp_path / "elsewhere"
    layout.write_building(elsewhere, "train", "0002", colour_frames([1, 2]))
    root = tmp_path / "root"
    layout.write_building(root, "train", "0001", colour_frames([1, 2, 3]))
    (root / "train" / "0002").symlink_to(elsewhere / "train" / "0002")
    (root / "train_tour" / "0002").symlink_to(elsewhere / "train_tour" / "0002")
    index = dataset.load_index(root, "train", progress=False)
    assert len(index.buildings) == 2 and len(index) == 9 + 4  # the linked building is not lost
    assert main(["check-data", str(root), "--quiet"]) == 0  # a warning, not an error
    out = capsys.readouterr().out
    assert "train_tour/0002/image-01.jpeg" in out and "outside the data root" in out


def test_check_data_reports_a_tour_folder_without_pairs_and_the_reverse(tmp_path, capsys):
    layout.write_building(tmp_path, "train", "0001", colour_frames([1, 2]))
    (tmp_path / "train_tour" / "0009").mkdir()
    image_files.write_image(tmp_path / "train_tour" / "0009" / "image-01.jpeg", np.zeros((16, 16, 3), np.uint8))
    (tmp_path / "train" / "0005").mkdir()
    (tmp_path / "train" / "0005" / "1.json").write_text(json.dumps({"image_a": "0001/image-01.jpeg",
                                                                      "image_b": "0001/image-02.jpeg"}))
    main(["check-data", str(tmp_path), "--quiet"])
    out = capsys.readouterr().out
    assert "train_tour/0009: has images but no pair folder train/0009" in out
    assert "train/0005: has pair files but no image folder train_tour/0005" in out


def test_a_killed_cache_build_resumes_where_it_stopped_and_builders_take_turns(tmp_path, capsys):
    import threading

    path = tmp_path / "cache.npy"
    filled = []

    def fill(rows, stop_after=None):
        if stop_after is not None and len(filled) >= stop_after:
            raise KeyboardInterrupt  # a kill during the third chunk
        filled.append(rows.tolist())
        return np.stack([np.full((2, 3), r, np.int16) for r in rows])

    with pytest.raises(KeyboardInterrupt):
        fileio.cached_rows(path, (10, 2, 3), np.int16, lambda rows: fill(rows, stop_after=2), key="k1", desc="t",
                           progress=False, chunk_rows=3)
    assert not path.exists() and (tmp_path / "cache.npy.building").exists()
    array = fileio.cached_rows(path, (10, 2, 3), np.int16, fill, key="k1", desc="t", progress=False, chunk_rows=3)
    assert "resuming the cache" in (out := capsys.readouterr().out) and "6 of 10 rows were built" in out
    assert filled == [[0, 1, 2], [3, 4, 5], [6, 7, 8], [9]]  # the second call built only the rows left
    np.testing.assert_array_equal(array[:, 0, 0], np.arange(10))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cache.lock", "cache.npy", "cache.sha1"]
    # a cache of another key is built anew; one of the same key is served as it is
    filled.clear()
    fileio.cached_rows(path, (10, 2, 3), np.int16, fill, key="k1", desc="t", progress=False)
    assert filled == []
    fileio.cached_rows(path, (10, 2, 3), np.int16, fill, key="k2", desc="t", progress=False)
    assert filled == [list(range(10))]
    # a second builder waits for the one holding the lock, then reads its result without building
    import fcntl

    filled.clear()
    with open(tmp_path / "cache.lock", "a+") as held:
        fcntl.flock(held, fcntl.LOCK_EX)
        result = []
        waiter = threading.Thread(target=lambda: result.append(fileio.cached_rows(
            path, (10, 2, 3), np.int16, fill, key="k2", desc="t", progress=False, rebuild=False)))
        (tmp_path / "cache.sha1").write_text("stale")  # so that the waiter has to take the lock
        waiter.start()
        waiter.join(0.5)
        assert waiter.is_alive()  # blocked on the lock
        (tmp_path / "cache.sha1").write_text("k2")  # the holder finished the same cache
    waiter.join(10)
    assert not waiter.is_alive() and filled == [] and result[0].shape == (10, 2, 3)


# ----------------------------------------------------------------------------------------------------
# the second probe's faults (issue 24)

def test_a_lock_or_log_that_is_a_link_is_refused_and_its_target_left_alone(tmp_path):
    victim = tmp_path / "users_file.txt"
    victim.write_text("precious")
    folder = tmp_path / "run"
    folder.mkdir()
    (folder / fileio.LOCK_NAME).symlink_to(victim)
    with pytest.raises(UserError, match=r"\.dreamnav\.lock is a symbolic link"):
        fileio.lock_folder(folder, "the workdir")
    (folder / "log.jsonl").symlink_to(victim)
    with pytest.raises(UserError, match=r"log\.jsonl is a symbolic link"):
        run_log.append_log(folder / "log.jsonl", {"step": 1})
    cache = tmp_path / "cache.npy"
    cache.with_suffix(".lock").symlink_to(victim)
    with pytest.raises(UserError, match=r"cache\.lock is a symbolic link"):
        fileio.cached_rows(cache, (2, 1), np.float32, lambda rows: np.zeros((len(rows), 1)), key="k", desc="d",
                           progress=False)
    assert victim.read_text() == "precious"


def test_a_predictions_file_with_a_member_twice_is_refused(small_root, tmp_path, capsys):
    import zipfile

    index = dataset.load_index(small_root, "train", progress=False)
    path = _predictions(tmp_path, index)
    with zipfile.ZipFile(path, "a") as z, pytest.warns(UserWarning, match="Duplicate name"):
        z.writestr("heading_deg.npy", z.read("range_m.npy"))
    assert main(["score", "--data", str(small_root), "--split", "train", "--quiet", "--pred", str(path)]) == 2
    assert "holds the array 'heading_deg' more than once" in capsys.readouterr().err


def test_pair_files_that_parse_badly_are_reported_not_raised(small_root, capsys):
    group = small_root / "train" / "0001"
    good = json.loads((group / "01_02.json").read_text())
    (group / "01_03.json").write_text('{"image_a": "0001/image-01.png", "image_b": "0001/image-03.png", '
                                      '"heading_num": 1' + "0" * 400 + ', "range_num": 0}')
    (group / "02_01.json").write_text("[" * 100_000 + "]" * 100_000)
    (group / "02_03.json").write_text(json.dumps({**good, "image_a": "0001/ima\u0000ge-02.png"}))
    (group / "3_1.json").write_text(json.dumps(good))  # 03_01 and 3_1: the same ids read as numbers
    _, problems = dataset.scan_split(small_root, "train", progress=False)
    found = {p.path.rsplit("/", 1)[-1]: (p.kind, p.message) for p in problems}
    assert found["01_03.json"][0] == "json_schema"  # a 400-digit label is no float
    assert found["02_01.json"] == ("json_parse", "does not parse as JSON (nesting too deep)")
    assert found["02_03.json"][0] == "json_schema" and "NUL" in found["02_03.json"][1]
    assert found["3_1.json"][0] == "ambiguous_order" and "03_01.json" in found["3_1.json"][1]
    assert main(["check-data", str(small_root), "--quiet"]) != 0
    assert "ambiguous_order" in capsys.readouterr().out


def test_a_checkpoint_that_cannot_be_saved_is_one_line_naming_the_step_and_the_intact_one(tmp_path, monkeypatch):
    real = checkpoints.save_checkpoint

    def full_disk(manager, step, state):
        if step >= 4:
            raise OSError(28, "No space left on device", str(manager.directory / str(step)))
        real(manager, step, state)

    monkeypatch.setattr(training, "save_checkpoint", full_disk)
    with pytest.raises(checkpoints.CheckpointSaveError, match=r"could not save step 4 in .*checkpoints: No space left on "
                                                           r"device \(.*checkpoints/4\); the newest intact checkpoint "
                                                           r"is step 2\."):
        _fit(tmp_path, [0.5, 0.4, 0.3, 0.2])
    assert checkpoints.checkpoint_manager(tmp_path).all_steps() == [2]


def test_an_os_error_no_check_foresaw_is_one_line_naming_the_path(monkeypatch, capsys):
    from dreamnav_jax import cli

    def fail(args):
        raise OSError(36, "File name too long", "/data/" + "x" * 300)

    parser = cli.build_parser
    monkeypatch.setattr(cli, "build_parser", lambda: _with_func(parser(), fail))
    assert main(["check-data", "/nowhere"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("error: /data/xxx") and "File name too long" in err


def _with_func(parser, func):
    real = parser.parse_args

    def parse_args(argv=None):
        args = real(argv)
        args.func = func
        return args

    parser.parse_args = parse_args
    return parser


@pytest.mark.parametrize("change, message", [
    ({"seed": "7"}, "seed = '7' is not a number"),
    ({"cell_m": 0}, "cell_m = 0 is not a number in"),
    ({"extent_m": 10 ** 9}, "extent_m = 1000000000 is not a number in"),
    ({"extent_m": 8192, "cell_m": 0.05}, "cells a side, more than 4096"),
    ({"style": "gothic"}, "style 'gothic' is not one of"),
])
def test_a_scene_file_of_bad_values_is_refused_before_any_memory_is_asked_for(tmp_path, change, message):
    from dreamnav_jax.synth import world

    record = {"generator_version": 1, "seed": 3, "style": "redbrick", "size_px": 64, "supersample": 1,
              "extent_m": 768, "cell_m": 1.0, **change}
    path = tmp_path / "scene.json"
    path.write_text(json.dumps(record))
    with pytest.raises(UserError, match=message):
        world.load_scene(path)


def test_untrusted_predictions_and_configs_are_validated_by_value(small_root, tmp_path, capsys):
    import io
    import zipfile

    index = dataset.load_index(small_root, "train", progress=False)
    score = ["score", "--data", str(small_root), "--split", "train", "--quiet", "--pred"]
    text = tmp_path / "text.npz"
    np.savez(text, heading_deg=np.array(["a"] * len(index)), range_m=np.zeros(len(index)), keys=index.keys,
             split=np.str_("train"))
    assert main(score + [str(text)]) == 2
    assert "heading_deg is stored as <U1 (text), not as numbers" in capsys.readouterr().err
    huge = tmp_path / "huge.npz"  # a header claiming 10¹³ values: refused before np.load allocates 36 TiB
    header = io.BytesIO()
    np.lib.format.write_array_header_1_0(header, {"descr": "<f4", "fortran_order": False, "shape": (10 ** 13,)})
    with zipfile.ZipFile(huge, "w") as z:
        z.writestr("heading_deg.npy", header.getvalue() + bytes(64))
    assert main(score + [str(huge)]) == 2
    assert "array 'heading_deg' claims shape (10000000000000,)" in capsys.readouterr().err
    for body, message in (("from dreamnav_jax.coarse.train import TrainConfig\ndef get_config():\n    return TrainConfig\n",
                           "returned the class TrainConfig, not a config"),
                          ("import sys\nsys.exit(0)\n", r"called sys.exit\(0\) while loading")):
        path = tmp_path / "exp.py"
        path.write_text(body)
        with pytest.raises(UserError, match=message):
            config_lib.load_experiment(path)


def test_pair_files_with_a_folder_for_an_image_or_a_name_not_utf8_are_reported(small_root, capsys):
    group = small_root / "train" / "0001"
    good = json.loads((group / "01_02.json").read_text())
    folder_image = good["image_b"].replace("image-02", "image-09")
    (small_root / "train_tour" / folder_image).mkdir()
    (group / "01_09.json").write_text(json.dumps({**good, "image_b": folder_image}))
    os.close(os.open(os.fsencode(group) + b"/\xff\xfe.json", os.O_CREAT | os.O_WRONLY))
    with open(os.fsencode(group) + b"/\xff\xfe.json", "w") as f:
        f.write(json.dumps(good))
    assert main(["check-data", str(small_root), "--quiet"]) == 1
    out = capsys.readouterr().out
    assert "is referenced by a pair file but is a folder, not an image file" in out
    assert "train/0001/\\xff\\xfe.json: is not a UTF-8 file name; rename it" in out


@pytest.mark.parametrize("line, message", [
    ('["a list"]', "not a log record"),
    ('{"kind": "train", "step": "3", "loss": 0.5}', "not a log record"),
    ('{"kind": "train", "step": 3, "loss": "low"}', "field 'loss' is 'low', not a number"),
])
def test_a_log_line_of_the_wrong_types_is_named(tmp_path, line, message):
    log = tmp_path / "log.jsonl"
    log.write_text('{"kind": "train", "step": 1, "loss": 0.9}\n' + line + "\n")
    with pytest.raises(UserError, match=rf"log.jsonl, line 2: {message}"):
        run_log.read_log(log)


def test_a_config_record_or_an_index_cache_of_the_wrong_types_is_refused_or_rebuilt(small_root, tmp_path, capsys):
    run = tmp_path / "run"
    run.mkdir()
    (run / config_lib.RECORD_NAME).write_text("[1, 2]")
    with pytest.raises(UserError, match="holds a list, not the object of a config record"):
        config_lib.read_record(run)
    index = dataset.load_index(small_root, "train", progress=False)
    cache = dataset.index_cache_path(small_root, "train")
    with np.load(cache) as z:
        fields = {k: z[k] for k in z.files}
    np.savez(cache, **{**fields, "heading_deg": fields["heading_deg"].astype(str)})
    rebuilt = dataset.load_index(small_root, "train", progress=False)
    assert "heading_deg (<U" in capsys.readouterr().out
    np.testing.assert_array_equal(rebuilt.heading_deg, index.heading_deg)
    np.savez(cache, **{**fields, "image_a": fields["image_a"] + 1000})
    dataset.load_index(small_root, "train", progress=False)
    assert "rows that point past its building or image lists" in capsys.readouterr().out


def _png_claiming(width: int, height: int, *, cut: bool = False) -> bytes:
    import struct
    import zlib

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    body = b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0))
    body += chunk(b"IDAT", zlib.compress(bytes(1000)))
    return body if cut else body + chunk(b"IEND", b"")


@pytest.mark.parametrize("cut", [False, True], ids=["whole", "cut_short"])
def test_an_image_whose_header_claims_60000_squared_pixels_is_refused_unread(small_root, cut, capsys):
    group = small_root / "train" / "0001"
    good = json.loads((group / "01_02.json").read_text())
    bomb = good["image_b"].rsplit(".", 1)[0].replace("image-02", "image-07") + ".png"
    (small_root / "train_tour" / bomb).write_bytes(_png_claiming(60000, 60000, cut=cut))
    (group / "01_07.json").write_text(json.dumps({**good, "image_b": bomb}))
    with pytest.raises(UserError, match=r"image-07.png cannot be used: its header claims"):
        image_files.load_image(small_root / "train_tour" / bomb)
    assert main(["check-data", str(small_root), "--quiet"]) == 1
    assert "image_oversized" in capsys.readouterr().out


def test_a_split_smaller_than_one_batch_is_one_line():
    from dreamnav_jax.data import loader

    with pytest.raises(UserError, match=r"holds 3 example\(s\), which cannot fill one batch of 8: set batch_size to at "
                                        r"most 3"):
        loader.train_batches([{"x": np.zeros(1)}] * 3, 8, seed=0)


def test_json_a_user_wrote_in_latin_1_nested_deep_or_broken_is_one_line_naming_the_file(tmp_path):
    """The class: every JSON file a user may edit or hand over is read by `fileio.read_json` / `parse_json`."""
    from dreamnav_jax.models import convert

    run = tmp_path / "run"
    run.mkdir()
    (run / config_lib.RECORD_NAME).write_bytes('{"name": "caf\u00e9"}'.encode("latin-1"))
    with pytest.raises(UserError, match=r"config.json: the config record of the run in .* is not UTF-8 text \(byte 13 is b.\\xe9"):
        config_lib.read_record(run)
    (run / config_lib.RECORD_NAME).write_text('{"name": "x",\n "steps": }')
    with pytest.raises(UserError, match=r"is not JSON \(line 2, column 11"):
        config_lib.read_record(run)
    header = b"[" * 200_000  # deeper than Python's parser recurses
    (tmp_path / "deep.safetensors").write_bytes(len(header).to_bytes(8, "little") + header)
    with pytest.raises(UserError, match=r"deep.safetensors: not a safetensors file \(its header nests its JSON deeper"):
        convert.read_safetensors(tmp_path / "deep.safetensors")
    (run / config_lib.RECORD_NAME).write_bytes(b'\xef\xbb\xbf{"__class__": "X"}')  # a byte-order mark: still UTF-8
    assert config_lib.read_record(run) == {"__class__": "X"}


def test_a_config_record_that_lacks_a_field_says_the_default_it_ran_with(tmp_path, capsys):
    from dreamnav_jax.coarse.train import TrainConfig

    record = config_lib.to_record(TrainConfig(name="r", data_root="d"))
    del record["coarse"]["angle_loss"]
    config = config_lib.from_record(record, TrainConfig, where="run/config.json")
    err = capsys.readouterr().err
    assert f"coarse.angle_loss={config.coarse.angle_loss!r}" in err and "run/config.json lacks 1 field(s)" in err
    config_lib.from_record(record, TrainConfig, where="run/config.json")
    assert capsys.readouterr().err == ""  # said once
    config_lib.from_record(config_lib.to_record(TrainConfig(name="r", data_root="d")), TrainConfig, where="whole")
    assert capsys.readouterr().err == ""


def test_a_runs_inputs_record_of_a_zero_size_and_a_pairs_file_with_a_byte_order_mark(tmp_path):
    from dreamnav_jax.coarse.train import INPUTS_NAME, TrainConfig, feature_size_of_run
    from dreamnav_jax.predictor import read_pairs_file

    (tmp_path / INPUTS_NAME).write_text('{"feature_size_px": [0, 64]}')
    with pytest.raises(UserError, match=r"inputs.json: feature_size_px is \[0, 64\], not \[width, height\]"):
        feature_size_of_run(TrainConfig(name="r", data_root=str(tmp_path)), tmp_path)
    (tmp_path / "pairs.txt").write_bytes("\ufeffa.png b.png\n".encode("utf-8"))
    assert read_pairs_file(tmp_path / "pairs.txt") == [(1, tmp_path / "a.png", tmp_path / "b.png")]


def test_a_command_stopped_by_ctrl_c_exits_130(tmp_path):
    """`train && submit` in a script must stop at a Ctrl-C: the status is 130, never 0. (`cli.entry` also ends the
    process at once then: a Stage I run interrupted while XLA compiled ended in SIGSEGV at the interpreter's teardown,
    measured outside the suite, where a compile that long is too slow to plant; this one interrupts a render.)"""
    import signal
    import time

    # Ctrl-C as a terminal's foreground job gets it: a suite started in the background (`nohup make test &`) hands
    # its processes SIGINT ignored, and Python keeps an ignored SIGINT ignored
    command = [sys.executable, "-c", "import signal; signal.signal(signal.SIGINT, signal.default_int_handler); "
               "from dreamnav_jax.cli import entry; entry()", "synth", "--out", str(tmp_path / "data"),
               "--buildings", "20", "--size", "64"]
    process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    seen = ""
    while "building" not in seen:  # the progress bar: the first building's render (and its compile) has begun
        chunk = process.stderr.read(64)
        assert chunk or process.poll() is None, "synth ended before it started rendering"
        seen += chunk
    time.sleep(1.0)
    process.send_signal(signal.SIGINT)
    err = process.stderr.read()
    assert process.wait(timeout=120) == 130, err[:1500] + " ... " + err[-500:]
    assert "interrupted" in err and "Traceback" not in err


def test_an_output_that_is_an_input_or_a_folder_is_refused_before_any_work_and_the_input_kept(small_root, tmp_path,
                                                                                              capsys):
    index = dataset.load_index(small_root, "train", progress=False)
    src, tgt = index.image_path(int(index.image_a[0])), index.image_path(int(index.image_b[0]))
    pixels = src.read_bytes()
    (tmp_path / "pairs.txt").write_text(f"{src} {tgt}\n")
    (tmp_path / "a_folder").mkdir()
    for out, message in ((src, "is " + str(src) + ", a file this command reads"),
                         (tmp_path / "pairs.txt", "a file this command reads"),
                         (tmp_path / "a_folder", "is a folder; name the file to write")):
        # the run does not exist: the output is checked before the models load
        assert main(["predict", "--pairs", str(tmp_path / "pairs.txt"), "--run", str(tmp_path / "no_run"),
                     "--out", str(out), "--quiet"]) == 2
        assert message in capsys.readouterr().err
    assert src.read_bytes() == pixels
    pred = tmp_path / "pred.npz"
    predictions.save_predictions(pred, index, np.zeros(len(index)), np.zeros(len(index)))
    before = pred.read_bytes()
    assert main(["submit", "--data", str(small_root), "--split", "train", "--pred", str(pred), "--out", str(pred),
                 "--quiet"]) == 2
    assert "a file this command reads" in capsys.readouterr().err and pred.read_bytes() == before


def test_a_damaged_checkpoint_in_a_read_only_run_falls_back_in_place(tmp_path, monkeypatch, capsys):
    _fit(tmp_path, [0.5, 0.4, 0.3, 0.2])  # checkpoints at steps 2 and 4
    (tmp_path / "checkpoints" / "4" / "params" / "_METADATA").write_bytes(b"")

    def read_only(*args, **kwargs):
        raise OSError(30, "Read-only file system")

    monkeypatch.setattr(checkpoints.os, "replace", read_only)  # we run as root: fake a read-only mount
    restored, step = checkpoints.restore_latest(checkpoints.checkpoint_manager(tmp_path), {"params": {"w": jnp.zeros(())}})
    assert step == 2 and float(restored["params"]["w"]) == 2.0
    assert "left it in place (Read-only file system) and restored step 2 instead" in capsys.readouterr().err


def test_a_config_of_another_model_size_names_the_array_that_differs(tmp_path, capfd):
    _fit(tmp_path, [0.5, 0.4])
    manager = checkpoints.checkpoint_manager(tmp_path)
    with pytest.raises(UserError, match=r"holds another model than this config builds: params/w: \(\) there, \(3,\) "
                                        r"here\. The config differs from the one the run was trained with"):
        checkpoints.restore_latest(manager, {"params": {"w": jnp.zeros((3,))}})
    assert "Traceback" not in capfd.readouterr().err  # nor tensorstore's reports of the reads it left


def test_a_real_full_disk_is_one_line_without_orbaxs_thread_tracebacks(tmp_path, capfd, caplog):
    """A 600 kB tmpfs (where this machine lets root mount one) that a 1.6 MB checkpoint cannot fit: orbax's save
    threads log their tracebacks (absl), which `fit` drops beside its one-line error."""
    import jax

    disk = tmp_path / "disk"
    disk.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=600k", "tmpfs", str(disk)], capture_output=True).returncode:
        pytest.skip("this machine does not let the suite mount a small tmpfs")
    try:
        manager = checkpoints.checkpoint_manager(disk / "run")

        def step(state, batch, i):
            return {"params": {"w": state["params"]["w"] + 1.0}}, {"loss": jnp.float32(0.5)}

        with pytest.raises(UserError, match=r"could not save step 2 in .*: No space left on device; no checkpoint"):
            training.fit({"params": {"w": jax.random.normal(jax.random.key(0), (400_000,))}}, step, iter([{}] * 4),
                         start=0, steps=4, batch_size=1, log_every=1, eval_every=1, checkpoint_every=2,
                         validate=lambda s: {}, manager=manager, log_path=disk / "run" / "log.jsonl", desc="t",
                         progress=False)
        err = capfd.readouterr().err
        assert "Traceback" not in err and "raised an exception" not in err, err[-3000:]
        logged = [r.getMessage()[:200] for r in caplog.records if r.levelname == "ERROR"]
        assert not logged, logged  # what a user's terminal would show (pytest holds the log records)
    finally:
        subprocess.run(["umount", "-l", str(disk)], capture_output=True)


def test_the_demo_and_refine_eval_refuse_contradictory_sizes_in_words(tmp_path, capsys):
    assert main(["demo", "--quick", "--full", "--out", str(tmp_path / "d"), "--quiet"]) == 2
    assert "--quick and --full are two different runs" in capsys.readouterr().err
    assert not (tmp_path / "d").exists()
    with pytest.raises(UserError, match=r"oracle_px=-1 >= 0"):
        config_lib.load_experiment("experiments/synth_refine.py", overrides=["oracle_px=-1"])
