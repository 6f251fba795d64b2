"""tools/monitor_calibration.py's figures on probes with a known truth."""
import importlib.util
from pathlib import Path

import numpy as np


def _tool():
    path = Path(__file__).resolve().parents[1] / "tools" / "monitor_calibration.py"
    spec = importlib.util.spec_from_file_location("monitor_calibration", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_calibration_counts_recall_false_alarms_and_the_shuffled_level():
    """Frames 0-9 truly 10 % worse with tile errors 3× the source's, frames 10-19 truly 10 % better with 0.5×,
    frames 20-39 tied with equal noise: the test finds every harmful window, never fires on helpful ones, and
    the shuffled tied windows act at about the level."""
    tool = _tool()
    rng = np.random.default_rng(0)
    rows, points = [], []
    for k in range(40):
        factor, truth = (3.0, 1.1) if k < 10 else (0.5, 0.9) if k < 20 else (1.0, 1.0)
        rows += [{"method": "none", "trial": 0, "frame": k, "mae_mm": 100.0},
                 {"method": "tta", "trial": 0, "frame": k, "mae_mm": 100.0 * truth}]
        es = np.abs(rng.normal(0, 10.0, 12))
        points.append({"trial": 0, "frame": k, "es": list(es), "ea": list(np.abs(rng.normal(0, 10.0 * factor, 12)))})
    res = tool.analyse(rows, points, "tta", windows=(2,), levels=(0.01,), shuffles=400)
    w = res["windows"]["2"]
    assert (w["n"], w["harmful"], w["tied_probes"]) == (39, 9, 20) and w["helpful"] >= 10  # (19, 20) is helpful too
    f = w["levels"]["0.01"]
    assert f["recall_harmful"] >= 0.8 and f["false_alarms_helpful"] == 0.0
    assert f["balanced_accuracy"] > 0.85 and f["never_act_balanced_accuracy"] == 0.5
    assert f["level_on_shuffled_tied"] <= 0.03
    assert any("recall on harmful" in line for line in tool.format_report(res))
