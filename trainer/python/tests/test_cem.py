import importlib.util
import pathlib

import numpy as np


def load_example():
    path = pathlib.Path(__file__).resolve().parents[1] / "examples" / "cem.py"
    spec = importlib.util.spec_from_file_location("rally_cem_example", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_cem_example_improves_the_return():
    cem = load_example()
    lines = []
    result = cem.run(generations=6, population=24, episodes=8, seed=0, eval_episodes=8,
                     log=lines.append)
    history = result["history"]
    assert len(history) == 6 and len(lines) == 7
    # The population's mean return on the common throws rises (every draw is seeded, so
    # this run is the same every time).
    assert history[-1] > history[0] + 0.1
    assert np.isfinite(result["theta"]).all()
