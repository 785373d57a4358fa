"""The config tree's one convention, end to end: every field error names its whole key path,
from a YAML file, from ``--set`` and from a config built in code; ``--set`` wins over the
file and the flags; ``batch`` forwards it and ``eval`` takes it."""

from __future__ import annotations

import dataclasses

import pytest
from tsmap.app.cli import _as_run_argv, _shared_run_parameters, main
from tsmap.app.config import (
    AppConfig,
    apply_overrides,
    build_run_config,
    from_dict,
    parse_overrides,
)
from tsmap.core import ConfigError

RUN_DEFAULTS = dict(source="synthetic", frames=None, start=0, pose="vo", depth="auto",
                    weights=None, mode="temporal", viewer="none", viewer_url=None, voxel=None,
                    max_depth=None, save_disparity=False, device="auto", config_file=None,
                    data_roots=None)


def test_parse_overrides_reads_each_value_as_yaml():
    tree = parse_overrides(["tsdf.voxel_size=0.05", "pose.source=kiss", "depth.weights=null",
                            "eval.lidar.tolerances_m=[0.1, 0.3]", "pipeline.fuse_delay_frames=0",
                            "viewer.rerun.announce=true"])
    assert tree == {"tsdf": {"voxel_size": 0.05}, "pose": {"source": "kiss"},
                    "depth": {"weights": None}, "eval": {"lidar": {"tolerances_m": [0.1, 0.3]}},
                    "pipeline": {"fuse_delay_frames": 0}, "viewer": {"rerun": {"announce": True}}}


@pytest.mark.parametrize("item", ["voxel_size", "=3", "tsdf..voxel_size=1", "tsdf.voxel_size"])
def test_malformed_set_items(item):
    with pytest.raises(ConfigError, match=r"^--set .*expected section\.key=value"):
        parse_overrides([item])


def test_a_section_and_its_key_cannot_both_be_set():
    with pytest.raises(ConfigError, match="is a section"):
        parse_overrides(["tsdf.voxel_size=0.05", "tsdf=1"])
    with pytest.raises(ConfigError, match="set to a value elsewhere"):
        parse_overrides(["tsdf=1", "tsdf.voxel_size=0.05"])


@pytest.mark.parametrize("item,message", [
    ("tsdf.voxel_size=-1", r"^tsdf\.voxel_size=-1\.0: expected"),
    ("depth.sgbm.block_size=4", r"^depth\.sgbm\.block_size=4: expected an odd number"),
    ("depth.network.mode=fast", r"^depth\.network\.mode='fast': expected one of temporal"),
    ("viewer.kind=window", r"^viewer\.kind='window': expected one of none, save"),
    ("pipeline.fuse_delay_frames=-2", r"^pipeline\.fuse_delay_frames=-2: expected"),
    ("depth.disparity_offset_px=40", r"^depth\.disparity_offset_px=40(\.0)?: expected"),
    ("pose.source=sonar", r"^pose\.source='sonar': expected one of vo"),
    ("eval.lidar.voxel_m=0", r"^eval\.lidar\.voxel_m=0(\.0)?: expected"),
    ("source.synthetic.height=50", r"^source\.synthetic\.height=50: expected"),
    ("tsdf.voxel_sise=0.1", r"^unknown config key tsdf\.voxel_sise \(known: .*voxel_size"),
    ("tsdf.voxel_size=big", r"^tsdf\.voxel_size: expected a number, got 'big'"),
])
def test_every_field_error_names_its_key_path(item, message):
    with pytest.raises(ConfigError, match=message):
        apply_overrides(AppConfig(), [item])


def test_a_yaml_file_names_the_key_path_too(tmp_path):
    path = tmp_path / "bad.yaml"
    path.write_text("depth:\n  sgbm:\n    num_disparities: 100\n")
    with pytest.raises(ConfigError, match=r"^depth\.sgbm\.num_disparities=100: expected a "
                                          "positive multiple of 16"):
        AppConfig.from_yaml_file(path)


def test_configs_check_themselves_wherever_they_are_made():
    """Validation lives in __post_init__, so dataclasses.replace checks too."""
    cfg = AppConfig()
    with pytest.raises(ConfigError, match=r"^block_size=2: expected"):
        dataclasses.replace(cfg.depth.sgbm, block_size=2)
    with pytest.raises(ConfigError, match=r"^fuse='all': expected one of every, keyframes"):
        dataclasses.replace(cfg.pipeline, fuse="all")


def test_set_wins_over_the_config_file_and_the_flags(tmp_path):
    path = tmp_path / "c.yaml"
    path.write_text("tsdf:\n  voxel_size: 0.2\npipeline:\n  checkpoint_every: 5\n")
    cfg = build_run_config(**{**RUN_DEFAULTS, "config_file": path, "voxel": 0.3,
                              "pose": "kiss"},
                           overrides=["tsdf.voxel_size=0.05", "pose.source=vo+kiss"])
    assert cfg.tsdf.voxel_size == 0.05 and cfg.pose.source == "vo+kiss"
    assert cfg.pipeline.checkpoint_every == 5  # what --set leaves alone stays the file's
    assert from_dict(AppConfig, {}).tsdf.voxel_size != 0.05


def test_run_reports_a_bad_set_on_one_line_and_writes_nothing(capsys, tmp_path):
    out = tmp_path / "run"
    code = main(["run", "synthetic", "--out", str(out), "--set", "tsdf.trunc_voxels=0"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1
    assert err[0].startswith("tsmap: error: tsdf.trunc_voxels=0")
    assert not out.exists()


def test_batch_forwards_each_set_item_to_its_runs():
    infos = {p.name: p.default for p in _shared_run_parameters()}
    argv = _as_run_argv("settings", ["tsdf.voxel_size=0.05", "pose.source=kiss"],
                        infos["settings"])
    assert argv == ["--set", "tsdf.voxel_size=0.05", "--set", "pose.source=kiss"]
    assert _as_run_argv("settings", [], infos["settings"]) is None


def test_a_run_folder_from_before_a_setting_was_retired_still_loads():
    """Its config.yaml holds the retired key at the value the code now keeps: it loads (for
    --resume and tsmap eval); any other value would have meant another behaviour."""
    import yaml
    from tsmap.app.config import RETIRED_KEYS

    tree = yaml.safe_load(AppConfig().to_yaml())
    for key, value in RETIRED_KEYS.items():
        node = tree
        *parents, leaf = key.split(".")
        for part in parents:
            node = node[part]
        node[leaf] = value
    assert from_dict(AppConfig, tree) == AppConfig()
    tree["pose"]["kiss"]["registration"] = "kiss"
    with pytest.raises(ConfigError, match=r"^pose\.kiss\.registration='kiss': this setting "
                                          r"was retired; only 'stereo' remains"):
        from_dict(AppConfig, tree)

