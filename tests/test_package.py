"""The package skeleton: version, CLI entry points, public surface, no torch on the robot side."""

from __future__ import annotations

import importlib.util
import os
import pkgutil
import subprocess
import sys

import pytest

import tactedge

# train/ is the only room of the package where torch may appear (export is installed as
# tactedge.export from export/, outside this tree), with the one benchmark that times torch's
# own training step; __main__ runs the CLI when imported.
TORCH_ROOMS = ("tactedge.train", "tactedge.bench.pretrain_step_cost")
# The ROS 2 node imports rclpy at its top: it is the ros extra, absent where the dev extra
# leaves it out (outside Linux). Where rclpy is installed it is checked like the rest.
NOT_IMPORTABLE = ("tactedge.__main__",
                  *(("tactedge.ros.node", "tactedge.bench.ros_bridge")
                    if importlib.util.find_spec("rclpy") is None else ()))


def robot_modules() -> list[str]:
    """Every module of the installed tactedge tree outside train/, found on disk (never
    imported here, so a torch import in train/__init__ cannot hide in this process)."""
    out: list[str] = []

    def walk(path: str, prefix: str) -> None:
        for m in pkgutil.iter_modules([path], prefix):
            if m.name.startswith(TORCH_ROOMS) or m.name in NOT_IMPORTABLE:
                continue
            out.append(m.name)
            if m.ispkg:
                walk(os.path.join(path, m.name.rpartition(".")[2]), m.name + ".")

    walk(tactedge.__path__[0], "tactedge.")
    # The benchmarks are installed as tactedge.bench from bench/, outside this tree: what
    # `tactedge bench` dispatches runs on the robot-side install too.
    bench = importlib.util.find_spec("tactedge.bench")
    assert bench is not None and bench.submodule_search_locations
    out.append("tactedge.bench")
    walk(list(bench.submodule_search_locations)[0], "tactedge.bench.")
    return ["tactedge", *sorted(out)]


def test_version_flag() -> None:
    out = subprocess.run(
        [sys.executable, "-m", "tactedge", "--version"], capture_output=True, text=True, check=True
    )
    assert out.stdout.strip() == f"tactedge {tactedge.__version__}"


def test_public_names_are_exactly_the_intended_ones() -> None:
    assert sorted(tactedge.__all__) == sorted(
        [
            "Bundle", "Classifier", "DaemonClient", "DaemonError", "Dataset", "DecisionFusion",
            "Frame",
            "FrameBatch",
            "FrameSource", "Normalizer", "Prediction", "RunningStats", "SensorGeometry",
            "WindowSpec", "Windower", "__version__", "default_model_path", "errors", "load_dataset",
            "open_sensor", "save_dataset",
        ]
    )
    for name in tactedge.__all__:
        assert getattr(tactedge, name) is not None
    assert tactedge.DaemonError is tactedge.errors.DaemonError  # the one class, not a copy


def test_robot_module_list_comes_from_the_tree() -> None:
    mods = robot_modules()
    # Spot checks that the walk descends into every room, not that the list is complete.
    for m in ("tactedge.cli", "tactedge.runtime.contact", "tactedge.commands.export",
              "tactedge.sources.usb", "tactedge.data.format", "tactedge.bench.model"):
        assert m in mods
    assert not [m for m in mods if m.startswith("tactedge.train")]


def test_robot_side_never_imports_torch() -> None:
    code = (
        "import importlib, sys\n"
        f"for m in {robot_modules()!r}:\n"
        "    importlib.import_module(m)\n"
        "import tactedge\n"
        "for name in tactedge.__all__: getattr(tactedge, name)\n"
        "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('torch', 'onnx'))\n"
        "print(','.join(bad))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "", f"robot-side import pulled in: {out.stdout.strip()}"


def test_unknown_attribute_raises() -> None:
    with pytest.raises(AttributeError):
        _ = tactedge.no_such_thing  # type: ignore[attr-defined]


def test_geometry_validates() -> None:
    g = tactedge.SensorGeometry()
    assert (g.taxels, g.adc_max) == (16, 255)
    assert tactedge.SensorGeometry.from_dict(g.to_dict()) == g
    with pytest.raises(tactedge.errors.ConfigError):
        tactedge.SensorGeometry(rows=0)
    with pytest.raises(tactedge.errors.ConfigError):
        tactedge.WindowSpec(length=10, stride=0)


def test_missing_extra_names_it() -> None:
    from tactedge.errors import MissingDependencyError, require

    with pytest.raises(MissingDependencyError, match=r"tactedge\[hid\]"):
        require("no_such_module_xyz", "hid", "HID skins")
