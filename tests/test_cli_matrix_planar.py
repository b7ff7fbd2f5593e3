"""Every method through every command on a small planar arm (tests/cli_matrix.py), and compare and check."""

import json

import pytest

from cli_matrix import CLI_METHODS, assert_refused, invoke, planar_case, run_every_command


@pytest.fixture(scope="module")
def case(tmp_path_factory):
    return planar_case(tmp_path_factory.mktemp("planar"))


@pytest.mark.parametrize("method", [m for m in CLI_METHODS if not m.startswith("rigid")])
def test_every_command(case, method, tmp_path):
    run_every_command(case, method, tmp_path)


@pytest.mark.parametrize("method", [m for m in CLI_METHODS if m.startswith("rigid")])
def test_rigid_needs_a_spatial_robot(case, tmp_path, method):
    assert_refused(case, method, "needs a spatial robot", tmp_path)


def test_compare_every_method(case, tmp_path):
    from diffeocal.compare import ALL_METHODS

    planar = [m for m in ALL_METHODS if not m.startswith("rigid")]  # the rigid frames are for spatial robots
    r = invoke("compare", "--robot", "planar-rr", "--data", case["dir"] / "train.csv", "--test",
               case["dir"] / "test.csv", "--out", tmp_path / "cmp", "--methods", ",".join(planar))
    assert r.exit_code == 0, r.output
    res = json.loads((tmp_path / "cmp" / "compare.json").read_text())
    assert set(res["methods"]) == set(planar)
    assert all("error" not in v for v in res["methods"].values()), res["methods"]
    nominal = res["methods"]["nominal"]["test"]["mean"]
    assert all(v["test"]["mean"] < nominal for k, v in res["methods"].items() if k != "nominal")
    assert (tmp_path / "cmp" / "compare.png").stat().st_size > 1000


def test_check(case, tmp_path):
    r = invoke("check", "--robot", "planar-rr", "--data", case["dir"] / "train.csv", "--json", tmp_path / "c.json")
    assert r.exit_code == 0, r.output
    assert json.loads((tmp_path / "c.json").read_text())["n"] == 20
