"""Estimator options are typed: each estimator's `Options` model checks them, the server
refuses bad ones at start and the evaluation CLI before any work, each with one line naming
the option; docs/configuration.md is generated from the models."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
from pydantic import BaseModel

from service.estimators import (
    Estimator,
    EstimatorOptions,
    EstimatorParams,
    OptionsError,
    estimator_class,
    register,
    validate_options,
)

ROOT = Path(__file__).resolve().parents[1]
BUILTIN = ("cascade", "learned-cascade", "nearest-view", "sift-pnp")


@pytest.mark.parametrize("name", BUILTIN)
def test_every_builtin_estimator_declares_a_strict_options_model(name):
    opts = estimator_class(name).Options
    assert issubclass(opts, EstimatorParams) and opts.model_config["extra"] == "forbid"
    assert validate_options(name, {}) == opts()
    with pytest.raises(OptionsError) as exc:
        validate_options(name, {"trunk_weigth": 1})
    msg = str(exc.value)
    assert "\n" not in msg and "option 'trunk_weigth': unknown option" in msg
    assert msg.startswith(f"estimator {name!r}")


@pytest.mark.parametrize(("name", "extra", "needle"), [
    ("learned-cascade", {"trunk_weight": -1},
     "option 'trunk_weight': Input should be greater than"),
    ("learned-cascade", {"align": "closest"}, "option 'align'"),
    ("learned-cascade", {"detect_max_sides": [16]}, "option 'detect_max_sides'"),
    ("learned-cascade", {"template_options": {"n_templatez": 3}},
     "option 'template_options.n_templatez'"),
    ("nearest-view", {"n_templates": 0}, "option 'n_templates'"),
    ("sift-pnp", {"detector": "yolo"}, "option 'detector'"),
    ("sift-pnp", {"detector_options": {"desc_radius": 0}}, "'detector_options.desc_radius'"),
])
def test_bad_values_are_refused_by_name(name, extra, needle):
    with pytest.raises(OptionsError, match=needle.replace("(", r"\(")):
        validate_options(name, extra)


def test_options_reach_the_estimator_as_its_model():
    from service.estimators.nearest_view import NearestViewOptions

    assert validate_options("sift-pnp", {"detector_options": {"n_templates": 8}}
                            ).detector_options == NearestViewOptions(n_templates=8)


def test_register_refuses_an_options_model_that_accepts_unknown_keys():
    class Loose(BaseModel):
        radius: float = 1.0

    class LooseEstimator(Estimator):
        Options = Loose

        def estimate(self, image, K):
            raise NotImplementedError

    with pytest.raises(TypeError, match="forbids unknown keys"):
        register("test-loose")(LooseEstimator)


def test_the_settings_add_runtime_options_the_estimator_has():
    from service.settings import Settings

    s = Settings(workers=1, estimator_options='{"top_k_views": 2}')
    assert s.estimator_extra(()) == {"top_k_views": 2}
    extra = s.estimator_extra(estimator_class("cascade").Options.model_fields)
    assert extra["spinning"] is False and extra["threads"] >= 1
    s = Settings(estimator="cascade", estimator_options='{"trunk_weigth": 1}')
    with pytest.raises(OptionsError, match="trunk_weigth"):
        s.estimator_params()
    s = Settings(estimator="learned-cascade",
                 estimator_options='{"threads": 3, "stages": 2}')
    assert s.estimator_params().threads == 3 and s.estimator_params().stages == 2


def test_the_server_refuses_bad_options_at_start():
    env = {**os.environ, "CAS6D_ESTIMATOR": "cascade",
           "CAS6D_ESTIMATOR_OPTIONS": '{"trunk_weigth": 1}'}
    r = subprocess.run([sys.executable, "-m", "service", "serve", "--port", "0"], cwd=ROOT,
                       env=env, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "trunk_weigth" in lines[0], r.stderr
    assert lines[0].startswith("invalid CAS6D_ESTIMATOR_OPTIONS: estimator 'cascade'")
    env["CAS6D_ESTIMATOR"] = "nearest-vue"
    r = subprocess.run([sys.executable, "-m", "service", "serve", "--port", "0"], cwd=ROOT,
                       env=env, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "nearest-vue" in r.stderr and "Traceback" not in r.stderr


def test_the_evaluation_cli_refuses_bad_options_before_any_work(capsys):
    from service.evaluate import main

    with pytest.raises(SystemExit) as exc:
        main(["bop", "--root", "/nonexistent", "--estimator", "nearest-view,cascade",
              "--option", "trunk_weigth=1"])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "error: estimator 'nearest-view': option 'trunk_weigth': unknown option" in err
    with pytest.raises(SystemExit):
        main(["bop", "--root", "/nonexistent", "--estimator", "learned-cascade", "--option",
              "trunk_weight=-2"])
    assert "option 'trunk_weight'" in capsys.readouterr().err


def test_an_estimator_built_in_code_checks_its_options_too():
    from service.estimators.nearest_view import NearestViewEstimator

    with pytest.raises(OptionsError, match="angles_degs"):
        NearestViewEstimator(None, EstimatorOptions(extra={"angles_degs": [0]}))


def test_the_configuration_doc_is_current():
    from service.config_doc import builtin_estimators, configuration_markdown

    assert builtin_estimators() == sorted(BUILTIN)
    doc = configuration_markdown()
    committed = (ROOT / "docs" / "configuration.md").read_text()
    assert committed == doc, "regenerate: python -m service config-doc -o docs/configuration.md"
    for name in BUILTIN:
        for field in estimator_class(name).Options.model_fields:
            assert f"| `{field}` |" in doc
    assert "| `CAS6D_ESTIMATOR_OPTIONS` |" in doc
