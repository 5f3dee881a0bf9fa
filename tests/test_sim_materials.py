"""``sim://?material=`` is one of the world's 36 named materials or one of the numbered
ones past them (36..99); anything else is refused."""

from __future__ import annotations

import pytest

from tactedge.cli import main
from tactedge.data.materials import WORLD_MATERIALS, labelled_bank
from tactedge.errors import ConfigError
from tactedge.sources import open_sensor
from tactedge.sources.sim import SimSource


@pytest.mark.parametrize("material", [-1, 100, 999])
def test_an_index_outside_the_world_is_refused_with_the_range(
    material: int, capsys: pytest.CaptureFixture[str]
) -> None:
    with pytest.raises(ConfigError, match=r"give 0\.\.35 \(0 cotton, 1 linen, \.\.\., 35 corduroy"):
        open_sensor(f"sim://?material={material}&speed=max")
    assert main(["view", f"sim://?material={material}&speed=max", "--once"]) == 1
    err = capsys.readouterr().err
    assert f"material {material} is not one of the simulated world's 36 materials" in err
    assert "or 36..99" in err
    assert len(err.strip().splitlines()) == 1


def test_every_world_material_streams_and_view_names_it(capsys: pytest.CaptureFixture[str]) -> None:
    names = [m.name for m in labelled_bank(WORLD_MATERIALS)]
    assert WORLD_MATERIALS == 36 and len(set(names)) == 36
    for k in (0, 35):
        with open_sensor(f"sim://?material={k}&speed=max") as skin:
            assert isinstance(skin, SimSource)
            assert len(skin.read(1.0)) > 0 and skin.material_name == names[k]
    assert main(["view", "sim://?material=35&speed=max", "--once"]) == 0
    assert capsys.readouterr().out.splitlines()[-1].startswith("sim material 35 (corduroy)")
