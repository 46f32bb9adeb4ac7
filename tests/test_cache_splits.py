"""nuScenes scene selections of ``sdprior cache``: the official splits (``--split``), scene lists (``--scenes``),
their library equivalents, and what the manifest records.

The fixture dataroot's scenes have synthetic names (scene-sdprior-0001/0002), so the tests copy it and give
the copy's scenes official names (:func:`official_dataroot`); the committed fixture is never changed.
"""

from __future__ import annotations

import hashlib
import json
import re
import shutil
import warnings
from pathlib import Path

import numpy as np
import pytest
from conftest import NUSCENES_ROOT, REPO, run_cli

from sdprior.cache import (
    CacheConfig,
    CacheDataset,
    build_cache,
    nuscenes_samples,
    read_manifest,
    select_samples,
    verify_cache,
)
from sdprior.errors import ConfigError, DatasetError, InputFileError
from sdprior.poses.nuscenes import NuScenesPoses
from sdprior.poses.nuscenes_splits import (
    SceneSelectionWarning,
    official_split_of,
    read_scene_list,
    split_names,
    split_scenes,
    split_version,
    splits_source,
)

VERSION = "v1.0-sdprior-fixture"
#: the fixture's scenes: D Street (40 samples), Summer Street (30 samples)
FIXTURE_SCENES = ("scene-sdprior-0001", "scene-sdprior-0002")
#: a small grid, so that the builds take a fraction of a second
SMALL = ("--range", "30x15", "--res", "0.5")


def official_dataroot(root: Path, names: tuple[str, str]) -> Path:
    """A copy of the fixture dataroot (tables and HD map) whose two scenes are called ``names``."""
    shutil.copytree(NUSCENES_ROOT / VERSION, root / VERSION)
    shutil.copytree(NUSCENES_ROOT / "maps", root / "maps")
    table = root / VERSION / "scene.json"
    scenes = json.loads(table.read_text())
    assert [s["name"] for s in scenes] == list(FIXTURE_SCENES)
    for scene, name in zip(scenes, names):
        scene["name"] = name
    table.write_text(json.dumps(scenes, indent=1))
    return root


@pytest.fixture(scope="module")
def mini(tmp_path_factory) -> Path:
    """Both scenes are mini_val's (and val's): scene-0103 (D Street, 40), scene-0916 (Summer Street, 30)."""
    return official_dataroot(tmp_path_factory.mktemp("mini"), ("scene-0103", "scene-0916"))


@pytest.fixture(scope="module")
def mixed(tmp_path_factory) -> Path:
    """scene-0103 (mini_val, val; 40 samples) and scene-0061 (mini_train, train; 30 samples)."""
    return official_dataroot(tmp_path_factory.mktemp("mixed"), ("scene-0103", "scene-0061"))


def scene_tokens(dataroot: Path) -> dict[str, str]:
    return {s["name"]: s["token"] for s in json.loads((dataroot / VERSION / "scene.json").read_text())}


def cache(capsys, store, dataroot, out, *extra) -> tuple[int, str, str]:
    return run_cli(capsys, "cache", "--sdmap", store, "--dataroot", dataroot, *SMALL, *extra, "--out", out)


# -- the lists --------------------------------------------------------------------------------------------


def test_the_split_lists_are_the_devkits():
    assert split_names() == ("train", "val", "test", "mini_train", "mini_val", "train_detect", "train_track")
    counts = {name: len(split_scenes(name)) for name in split_names()}
    assert counts == {
        "train": 700,
        "val": 150,
        "test": 150,
        "mini_train": 8,
        "mini_val": 2,
        "train_detect": 350,
        "train_track": 350,
    }
    train, val, test = (split_scenes(n) for n in ("train", "val", "test"))
    assert len(set(train + val + test)) == 1000  # the devkit's own assertion
    assert train == sorted(set(split_scenes("train_detect")) | set(split_scenes("train_track")))
    assert split_scenes("mini_val") == ["scene-0103", "scene-0916"]
    assert split_scenes("mini_train")[0] == "scene-0061"
    assert all(re.fullmatch(r"scene-\d{4}", s) for s in train + val + test)
    # mini is a subset of trainval, but not of train: two mini_train scenes are val scenes
    assert set(split_scenes("mini_val")) <= set(val)
    assert {official_split_of(s) for s in split_scenes("mini_train")} == {"train", "val"}
    assert official_split_of("scene-sdprior-0001") is None
    assert [split_version(n) for n in ("train", "val", "test", "mini_val")] == [
        "v1.0-trainval",
        "v1.0-trainval",
        "v1.0-test",
        "v1.0-mini",
    ]


def test_the_split_lists_say_where_they_come_from():
    source = splits_source()
    assert source["repository"] == "nutonomy/nuscenes-devkit"
    assert source["path"] == "python-sdk/nuscenes/utils/splits.py"
    assert re.fullmatch(r"[0-9a-f]{40}", source["commit"]) and re.fullmatch(r"[0-9a-f]{40}", source["blob"])
    assert re.fullmatch(r"[0-9a-f]{64}", source["sha256"]) and source["commit"] in source["url"]
    document = json.loads((REPO / "sdprior" / "_data" / "nuscenes_splits.json").read_text())
    assert "Apache License, Version 2.0" in document["licence"] and "Motional" in document["licence"]
    assert (REPO / document["generated_by"]).is_file()  # the script that regenerates the file is committed


def test_unknown_split_lists_the_known_ones():
    with pytest.raises(ConfigError) as exc:
        split_scenes("vall")
    assert "unknown nuScenes split 'vall' (known: train, val, test, mini_train, mini_val" in str(exc.value)


# -- --split ----------------------------------------------------------------------------------------------


def test_split_takes_exactly_the_samples_of_its_scenes(tmp_path, mixed, boston_store, capsys):
    poses = NuScenesPoses(mixed)
    out = tmp_path / "val"
    status, printed, err = cache(
        capsys, boston_store, mixed, out, "--split", "mini_val", "--hdmap", "auto", "--instances"
    )
    assert status == 0, err
    assert err.strip() == (
        f"sdprior: warning: 1 of the 2 scenes of split 'mini_val' is in {mixed} ({VERSION}); "
        "selecting their 40 samples (the whole split is in v1.0-mini)"
    )
    assert f"{out}: 40 samples of 1 scene (split 'mini_val') in 1 chunks" in printed
    ds = CacheDataset(out)
    assert ds.sample_ids == poses.sample_tokens("scene-0103")
    assert np.array_equal(ds.poses, poses.poses_at(ds.sample_ids))
    assert ds.arrays == ["sd", "gt", "instances"] and ds[0]["gt"].any()
    selection = ds.selection
    assert selection is not None and read_manifest(out)["selection"] == selection
    source = splits_source()
    assert selection == {
        "source": "nuscenes",
        "dataroot": str(mixed),
        "version": VERSION,
        "split": "mini_val",
        "split_scenes": 2,
        "split_source": f"nutonomy/nuscenes-devkit@{source['commit']}:python-sdk/nuscenes/utils/splits.py",
        "scenes_file": None,
        "scenes": ["scene-0103"],
    }
    status, _, err = cache(capsys, boston_store, mixed, tmp_path / "train", "--split", "mini_train")
    assert status == 0 and "1 of the 8 scenes of split 'mini_train' is in" in err
    assert CacheDataset(tmp_path / "train").sample_ids == poses.sample_tokens("scene-0061")


def test_a_split_the_dataroot_holds_whole_gives_no_warning(tmp_path, mini, boston_store, capsys):
    status, printed, err = cache(capsys, boston_store, mini, tmp_path / "c", "--split", "mini_val")
    assert status == 0 and err == ""
    ds = CacheDataset(tmp_path / "c")
    assert ds.sample_ids == NuScenesPoses(mini).sample_tokens() and len(ds) == 70
    assert ds.selection["scenes"] == ["scene-0103", "scene-0916"] and "of 2 scenes (split 'mini_val')" in printed
    status, _, err = cache(capsys, boston_store, mini, tmp_path / "v", "--split", "val")  # mini_val is part of val
    assert status == 0 and "2 of the 150 scenes of split 'val' are in" in err and "v1.0-trainval" in err
    assert CacheDataset(tmp_path / "v").sample_ids == ds.sample_ids


def test_without_a_selection_the_manifest_records_every_scene(tmp_path, boston_store, capsys):
    status, _, _ = cache(capsys, boston_store, NUSCENES_ROOT, tmp_path / "c")
    assert status == 0
    assert CacheDataset(tmp_path / "c").selection == {
        "source": "nuscenes",
        "dataroot": str(NUSCENES_ROOT),
        "version": VERSION,
        "split": None,
        "scenes_file": None,
        "scenes": None,
    }


# -- --scenes ---------------------------------------------------------------------------------------------


def test_scene_list_by_name_and_by_token(tmp_path, mini, boston_store, capsys):
    tokens = scene_tokens(mini)
    listed = tmp_path / "geo_val.txt"
    listed.write_text(f"# my split\n\n{tokens['scene-0916']}   # Summer Street, by token\nscene-0103\n")
    assert read_scene_list(listed) == [(3, tokens["scene-0916"]), (4, "scene-0103")]
    out = tmp_path / "c"
    status, printed, err = cache(capsys, boston_store, mini, out, "--scenes", listed)
    assert status == 0 and err == ""
    assert f"70 samples of 2 scenes ({listed})" in printed
    ds = CacheDataset(out)
    assert ds.sample_ids == NuScenesPoses(mini).sample_tokens()  # the dataroot's order, not the file's
    assert ds.selection["scenes"] == ["scene-0103", "scene-0916"] and ds.selection["split"] is None
    assert ds.selection["scenes_file"] == {
        "path": str(listed),
        "sha256": hashlib.sha256(listed.read_bytes()).hexdigest(),
    }
    by_split = tmp_path / "s"
    assert cache(capsys, boston_store, mini, by_split, "--split", "mini_val")[0] == 0
    assert read_manifest(by_split)["samples_sha256"] == read_manifest(out)["samples_sha256"]  # the same samples
    only = tmp_path / "one.txt"
    only.write_text(f"{tokens['scene-0916']}\n")
    assert cache(capsys, boston_store, mini, tmp_path / "o", "--scenes", only)[0] == 0
    assert CacheDataset(tmp_path / "o").sample_ids == NuScenesPoses(mini).sample_tokens("scene-0916")


def test_a_scene_listed_twice_is_taken_once(tmp_path, mini, boston_store, capsys):
    listed = tmp_path / "twice.txt"
    listed.write_text(f"scene-0103\n{scene_tokens(mini)['scene-0103']}\n")
    status, _, err = cache(capsys, boston_store, mini, tmp_path / "c", "--scenes", listed)
    assert status == 0
    assert (
        err.strip()
        == f"sdprior: warning: {listed} names 1 scene more than once (scene-0103 (lines 1, 2)); each is selected once"
    )
    assert len(CacheDataset(tmp_path / "c")) == 40


def test_an_unknown_scene_names_the_first_few_and_where_they_are(tmp_path, mini, capsys):
    listed = tmp_path / "geo.txt"
    listed.write_text("scene-0103\n" + "".join(f"scene-{n:04d}\n" for n in (77, 78, 79, 80, 81, 82)) + "nope\n")
    with pytest.raises(DatasetError) as exc:
        select_samples(dataroot=mini, scenes_file=listed)
    message = str(exc.value)
    assert message.startswith(
        f"{listed}: 7 of its 8 scenes are not in {mini} ({VERSION}, 2 scenes: scene-0103, scene-0916)"
    )
    assert (
        "scene-0077 (line 2), scene-0078 (line 3), scene-0079 (line 4), scene-0080 (line 5), scene-0081 (line 6), ..."
        in message
    )
    assert message.endswith("; of them, 6 are nuScenes test scenes (v1.0-test)")


# -- the library ------------------------------------------------------------------------------------------


def test_the_library_selects_the_same(tmp_path, mixed, boston_store):
    with pytest.warns(SceneSelectionWarning, match="1 of the 2 scenes of split 'mini_val'"):
        selected = select_samples(dataroot=mixed, split="mini_val", hdmap="auto")
    assert selected.samples.sample_ids == NuScenesPoses(mixed).sample_tokens("scene-0103")
    assert selected.hd_sources == [str(mixed / "maps" / "expansion" / "boston-seaport.json")] * 40
    assert selected.selection["split"] == "mini_val" and selected.selection["scenes"] == ["scene-0103"]
    listed = tmp_path / "l.txt"
    listed.write_text("scene-0061\n")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        by_list = nuscenes_samples(mixed, VERSION, scenes_file=listed)
    assert by_list.samples.sample_ids == NuScenesPoses(mixed).sample_tokens("scene-0061")
    out = tmp_path / "c"
    build_cache(out, selected, {"boston-seaport": boston_store}, progress=False)
    assert CacheDataset(out).selection == selected.selection
    for kwargs, error, fragment in (
        ({"dataroot": mixed, "split": "test"}, DatasetError, "none of the 150 scenes of split 'test'"),
        ({"dataroot": mixed, "split": "nope"}, ConfigError, "unknown nuScenes split 'nope'"),
        ({"dataroot": mixed, "split": "val", "scenes_file": listed}, ConfigError, "not both"),
        ({"split": "val"}, ConfigError, "give dataroot"),
        ({"av2_root": tmp_path, "split": "val"}, ConfigError, "an Argoverse 2 split is a directory"),
        ({"pose_file": listed, "scenes_file": listed}, ConfigError, "pose_file is a sample source of its own"),
        ({"lane_spacing_m": 5.0, "split": "val"}, ConfigError, "lane_spacing_m is a sample source of its own"),
        ({"dataroot": mixed, "scenes_file": tmp_path / "none.txt"}, InputFileError, "scene list not found"),
    ):
        with pytest.raises(error, match=re.escape(fragment)):
            select_samples(**kwargs)


def test_repair_and_library_rebuilds_keep_the_selection(tmp_path, mini, boston_store, capsys):
    out = tmp_path / "c"
    assert cache(capsys, boston_store, mini, out, "--split", "mini_val", "--chunk-size", "32")[0] == 0
    recorded = read_manifest(out)["selection"]
    assert recorded["split"] == "mini_val"
    (out / "chunks" / "sd-00001.npy").unlink()
    status, printed, _ = run_cli(capsys, "cache", "verify", "--repair", out)
    assert status == 0 and "rebuilt 1 of 3 chunks" in printed
    assert read_manifest(out)["selection"] == recorded
    samples = NuScenesPoses(mini).pose_set()
    config = CacheConfig.from_dict(read_manifest(out)["config"])
    build_cache(out, samples, {"boston-seaport": boston_store}, config, progress=False)  # bare poses
    assert read_manifest(out)["selection"] == recorded and verify_cache(out, progress=False)["ok"] == 3
