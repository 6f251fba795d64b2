"""tools/train_memory.py and tools/train_throughput.py (behind docs/TRAINING.md's figures) run end to end on
small inputs and print their tables."""
import sys
from pathlib import Path

TOOLS = Path(__file__).resolve().parents[1] / "tools"


def _tool(name):
    sys.path.insert(0, str(TOOLS))
    try:
        import importlib

        return importlib.import_module(name)
    finally:
        sys.path.remove(str(TOOLS))


def test_train_memory_prints_peak_rss_per_size(tmp_path, capsys):
    tool = _tool("train_memory")
    assert tool.main(["--frames", "12", "24", "--loaders", "stream", "--size", "48x64", "--steps", "2",
                      "--workers", "1", "--scratch", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    rows = [line for line in out.splitlines() if line.startswith("| 12 |") or line.startswith("| 24 |")]
    assert len(rows) == 2 and all(float(r.split("|")[4]) > 50 for r in rows)  # MiB of a real torch process
    assert len(list((tmp_path / "rec24" / "rgb").glob("*.png"))) == 24


def test_train_throughput_prints_samples_per_second(tmp_path, capsys):
    tool = _tool("train_throughput")
    assert tool.main(["--settings", "1x0", "1x1", "--size", "48x64", "--steps", "2", "--batch", "4", "--width", "8",
                      "--scratch", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    rows = [line for line in out.splitlines() if line.startswith("| 1 |")]
    assert len(rows) == 2 and all(float(r.split("|")[4]) > 0 for r in rows)
