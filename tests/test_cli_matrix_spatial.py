"""Every method through every command on a small 6-axis arm, positions and full poses (tests/cli_matrix.py)."""

import json

import pytest

from cli_matrix import CLI_METHODS, POSE_METHODS, assert_refused, invoke, run_every_command, spatial_case


@pytest.fixture(scope="module")
def positions(tmp_path_factory):
    return spatial_case(tmp_path_factory.mktemp("spatial"), pose=False)


@pytest.fixture(scope="module")
def poses(tmp_path_factory):
    return spatial_case(tmp_path_factory.mktemp("poses"), pose=True)


@pytest.mark.parametrize("method", CLI_METHODS)
def test_every_command_positions(positions, method, tmp_path):
    run_every_command(positions, method, tmp_path)


@pytest.mark.parametrize("method", POSE_METHODS)
def test_every_command_poses(poses, method, tmp_path):
    run_every_command(poses, method, tmp_path)


@pytest.mark.parametrize("method", [m for m in CLI_METHODS if m not in POSE_METHODS])
def test_position_only_methods_refuse_poses(poses, method, tmp_path):
    assert_refused(poses, method, "--ignore-orientation", tmp_path)


def test_compare_and_check_poses(poses, tmp_path):
    r = invoke("compare", "--robot", "ur5e", "--data", poses["dir"] / "train.csv", "--test", poses["dir"] / "test.csv",
               "--out", tmp_path / "cmp", "--methods", "nominal,parametric,diffeo-linear,parametric+diffeo")
    assert r.exit_code == 0, r.output
    res = json.loads((tmp_path / "cmp" / "compare.json").read_text())
    assert res["methods"]["parametric+diffeo"]["test"]["mean"] < res["methods"]["nominal"]["test"]["mean"]
    r = invoke("check", "--robot", "ur5e", "--data", poses["dir"] / "train.csv", "--json", tmp_path / "c.json")
    assert r.exit_code == 0, r.output
    assert json.loads((tmp_path / "c.json").read_text())["task"] == "pose"
