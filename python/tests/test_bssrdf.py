"""The Python package: runs and their values, checks, the catalogue, and node kinds written
in Python, cached like built-in kinds."""

from pathlib import Path

import numpy as np
import pytest

import bssrdf

REPO = Path(__file__).resolve().parents[2]
CONTROLLED = REPO / "graphs/controlled.ron"
SINGLE = REPO / "graphs/single-image.ron"


def test_a_run_gives_the_profile_and_the_depth_as_numpy_and_reruns_from_the_cache(tmp_path):
    result = bssrdf.run(CONTROLLED, cache_dir=tmp_path / "cache", out=tmp_path / "out")
    surface = result.outputs["capture.surface"]
    assert surface["front_depth"].shape == (160, 200) and surface["front_depth"].dtype == np.float32
    assert surface["mask"].dtype == np.bool_ and surface["mask"].sum() > 10000
    assert result["capture.image"].shape == (160, 200, 3)
    profile = result["scale.profile"]
    rd = np.array(profile["channels"][1]["rd"])
    assert rd[0] > 0 and np.all(np.diff(rd) <= 0), "the smoothed profile is positive and falls"
    # The bundled marble's true reduced albedo is 0.9984 in green.
    assert abs(result["dipole.dipole"]["reduced_albedo"][1] - 0.9984) < 0.002
    assert {n["status"] for n in result.nodes} == {"ran"}
    assert all(set(n) >= {"id", "status", "key", "seconds"} for n in result.nodes)
    assert (tmp_path / "out/run.json").is_file() and (tmp_path / "out/profile.json").is_file()
    again = bssrdf.run(CONTROLLED, cache_dir=tmp_path / "cache", outputs=["scale.profile"])
    assert {n["status"] for n in again.nodes} == {"cached"}
    assert again["scale.profile"] == profile


def test_overrides_and_swaps_reach_the_graph(tmp_path):
    result = bssrdf.run(CONTROLLED, set={"basis.count": 12}, swap={"solve": "dense_solve"},
                        cache_dir=tmp_path / "cache", outputs=["solve.profile"])
    channel = result["solve.profile"]["channels"][0]
    assert channel["basis"]["count"] == 12 and len(channel["raw_bins"]) == 12


def test_check_raises_one_error_listing_every_problem(tmp_path):
    graph = tmp_path / "bad.ron"
    graph.write_text("""(nodes: [
        (id: "a", kind: "no_such_kind"),
        (id: "b", kind: "known_light", params: (direction: "up", strength: 2.0)),
        (id: "c", kind: "irradiance_maps", inputs: (lights: "b.lights", surface: "b.lights")),
    ])""")
    with pytest.raises(bssrdf.GraphError) as e:
        bssrdf.check(graph)
    text = str(e.value)
    assert "unknown kind `no_such_kind`" in text
    assert "unknown parameter `strength`" in text and "`direction`" in text
    assert "expects surface but `b.lights` is light_set" in text
    assert len(e.value.problems) >= 4
    assert bssrdf.check(CONTROLLED) is None
    with pytest.raises(bssrdf.GraphError):
        bssrdf.run(graph)


def test_the_catalogue_lists_every_kind_with_its_ports_and_parameters():
    kinds = {k["kind"]: k for k in bssrdf.nodes()}
    assert "command" in kinds and "depth_layers" in kinds
    assert any(p["name"] == "inflation" for p in kinds["depth_layers"]["params"])


def flat_depth(matte, height):
    rows, cols = np.nonzero(matte)
    width = max(np.ptp(rows), np.ptp(cols)) + 1
    return {"mask": matte, "front_depth": np.where(matte, height, 0).astype(np.float32), "pixel_size": 1.0 / width,
            "distance_unit": "object_width"}


def test_a_python_node_swaps_in_is_cached_and_reruns_when_its_source_changes(tmp_path):
    @bssrdf.node(kind="test_slab_depth", inputs={"matte": "mask"}, outputs={"surface": "surface"},
                 params={"height": 0.1})
    def slab(matte, height):
        return flat_depth(matte, height)

    cache = tmp_path / "cache"
    run = lambda **kw: bssrdf.run(SINGLE, swap={"depth": "test_slab_depth"}, cache_dir=cache,  # noqa: E731
                                  outputs=["depth.surface", "scale.profile"], **kw)
    first = run()
    assert first.status("depth") == "ran"
    assert np.allclose(first["depth.surface"]["front_depth"][first["depth.surface"]["mask"]], 0.1)
    assert first.status("depth") == "ran" and first["scale.profile"]["channels"][0]["rd"][0] > 0
    assert run().status("depth") == "cached"
    assert run(set={"depth.height": 0.2}).status("depth") == "ran"

    @bssrdf.node(kind="test_slab_depth", inputs={"matte": "mask"}, outputs={"surface": "surface"},
                 params={"height": 0.1})
    def slab_edited(matte, height):
        return flat_depth(matte, height * 1.0)  # the same result from another source

    assert run().status("depth") == "ran", "an edited function came from the cache"


def test_a_failing_python_node_names_itself_and_its_exception_and_the_rest_runs(tmp_path):
    @bssrdf.node(kind="test_broken_depth", inputs={"matte": "mask"}, outputs={"surface": "surface"})
    def broken(matte):
        raise ValueError("the matte is too small for this method")

    with pytest.raises(bssrdf.RunError) as e:
        bssrdf.run(SINGLE, swap={"depth": "test_broken_depth"}, cache_dir=tmp_path / "cache",
                   outputs=["light.lights"])
    text = str(e.value)
    assert "`depth` (test_broken_depth)" in text and "ValueError: the matte is too small" in text
    statuses = {n["id"]: n["status"] for n in e.value.result.nodes}
    assert statuses["depth"] == "failed" and statuses["light"] == "ran"
    assert "light.lights" in e.value.result.outputs


def test_a_python_node_must_return_what_it_declares(tmp_path):
    @bssrdf.node(kind="test_wrong_depth", inputs={"matte": "mask"}, outputs={"surface": "surface"})
    def wrong(matte):
        return {"mask": matte, "front_depth": np.zeros((3, 3), np.float32), "pixel_size": 1.0,
                "distance_unit": "object_width"}

    with pytest.raises(bssrdf.RunError) as e:
        bssrdf.run(SINGLE, swap={"depth": "test_wrong_depth"}, cache_dir=tmp_path / "cache",
                   outputs=["depth.surface"])
    assert "output `surface` (surface)" in str(e.value) and "front depth has 9 pixels" in str(e.value)
    with pytest.raises(ValueError, match="unknown value type `surfac`"):
        bssrdf.node(kind="test_typo", inputs={}, outputs={"s": "surfac"})(lambda: None)
    with pytest.raises(ValueError, match="built-in kind"):
        bssrdf.node(kind="depth_layers", inputs={}, outputs={"s": "surface"})(lambda: None)
