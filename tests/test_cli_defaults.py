"""The command line's defaults are the defaults of the parameters they set, written once where each is defined.

Each test parses a command line that gives only the required options and compares what the command
would run with against the dataclass (``SolveParams``, ``BuildParams``, ``BatchSettings``) or the
keyword default of the function the option feeds.
"""

from __future__ import annotations

import argparse
import inspect

import pytest

from lgi_gpu.batch import runner as batch
from lgi_gpu.capture.gaps import fill_gaps
from lgi_gpu.cli.main import build_parser, solve_params
from lgi_gpu.core import pipeline
from lgi_gpu.core.pipeline import BuildParams, SolveParams
from lgi_gpu.datasets.ict import default_dataset

REQUIRED = {
    "build": [],
    "build-set": ["--kind", "jaw"],
    "verify": [],
    "demo": [],
    "solve": ["--index", "i.npz", "--markers", "m.npz"],
    "solve-set": ["--index", "i.npz", "--markers", "m.npz"],
    "batch": ["--index", "i.npz", "--out-dir", "out"],
    "rig": ["--index", "i.npz"],
    "fit-actor": ["--take", "t.c3d"],
    "layout-from-take": ["--take", "t.c3d"],
}


def _keyword_default(function, name):
    return inspect.signature(function).parameters[name].default


@pytest.fixture(scope="module")
def parser():
    return build_parser()


def _defaults(parser, command):
    return parser.parse_args([command, *REQUIRED[command]])


def _help(parser, command, dest) -> str:
    """The help line of option ``dest`` of ``command`` as ``lgi COMMAND --help`` prints it."""
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction)).choices[command]
    action = next(a for a in sub._actions if a.dest == dest)
    return " ".join(sub._get_formatter()._expand_help(action).split())


def test_solve_runs_with_the_solve_params_defaults(parser):
    assert solve_params(_defaults(parser, "solve")) == SolveParams()


@pytest.mark.parametrize("command", ["solve", "solve-set", "batch"])
def test_every_temporal_weight_is_the_solve_params_one(parser, command):
    assert _defaults(parser, command).temporal_weight == SolveParams().temporal_weight
    assert f"default {SolveParams().temporal_weight}" in _help(parser, command, "temporal_weight")


@pytest.mark.parametrize("command", ["build", "build-set"])
def test_builds_run_with_the_build_params_defaults(parser, command):
    args = _defaults(parser, command)
    assert BuildParams(weight_method=args.weights, weight_resolution=args.weight_resolution) == BuildParams()


def test_batch_runs_with_the_batch_settings_defaults(parser):
    assert batch.settings_from_args(_defaults(parser, "batch")) == batch.BatchSettings()
    # and those are the solve's where the two share a parameter
    assert batch.BatchSettings().temporal_weight == SolveParams().temporal_weight
    assert batch.BatchSettings().method == SolveParams().method
    assert batch.BatchSettings().backend == _keyword_default(pipeline.solve, "backend")


@pytest.mark.parametrize("command", ["solve", "solve-set", "verify", "demo", "batch", "rig"])
def test_every_backend_default_is_the_solves(parser, command):
    assert _defaults(parser, command).backend == _keyword_default(pipeline.solve, "backend")


@pytest.mark.parametrize("command", ["build", "build-set", "verify", "fit-actor"])
def test_every_pose_count_is_the_default_datasets(parser, command):
    assert _defaults(parser, command).poses == _keyword_default(default_dataset, "n_poses")


@pytest.mark.parametrize("command", ["solve", "solve-set"])
def test_gap_filling_defaults_to_fill_gaps_own_method(parser, command):
    assert _defaults(parser, command).fill_method == _keyword_default(fill_gaps, "method")


def test_options_in_mm_leave_the_dataset_unit_defaults_to_their_functions(parser):
    """--threshold-mm, --noise-mm and --max-distance-mm are converted to dataset units only when given;
    the help shows the function's default in mm."""
    from lgi_gpu.capture.actor_fit import fit_actor_neutral, fit_actor_to_take
    from lgi_gpu.capture.layout_from_take import layout_from_points
    from lgi_gpu.evaluation.verify import verify_index

    units_per_mm = SolveParams().units_per_mm
    for command, dest, function, name in [("verify", "threshold_mm", verify_index, "threshold"),
                                          ("fit-actor", "noise_mm", fit_actor_neutral, "noise"),
                                          ("fit-actor", "max_distance_mm", fit_actor_to_take, "max_distance"),
                                          ("layout-from-take", "max_distance_mm", layout_from_points, "max_distance")]:
        assert getattr(_defaults(parser, command), dest) is None
        shown = f"{_keyword_default(function, name) / units_per_mm:g}"
        assert f"default {shown}" in _help(parser, command, dest), (command, dest)


def test_verify_without_a_threshold_uses_verify_index_default(small_index, tmp_path, monkeypatch, capsys):
    from lgi_gpu.cli import main as cli
    from lgi_gpu.cli.main import main
    from lgi_gpu.core.index import save_index
    from lgi_gpu.evaluation import verify

    calls = []
    real = verify.verify_index
    monkeypatch.setattr(cli, "verify_index", lambda index, **kwargs: calls.append(kwargs) or real(index, **kwargs))
    path = save_index(small_index, tmp_path / "index.npz")
    main(["verify", "--index", str(path), "--quiet"])
    main(["verify", "--index", str(path), "--quiet", "--threshold-mm", "0.5"])
    capsys.readouterr()
    assert "threshold" not in calls[0]
    assert calls[1]["threshold"] == pytest.approx(0.5 * SolveParams().units_per_mm)
