"""`proxytta bench`, device side, in one place: what the runtime is timed against and how.

- runner.py: the orchestration (`run_bench`): the torch reference, the runtime and the monitored runtime in turn
  on the same frames, the parity row, reduced precision, other sizes; the torch side is passed in (`References`,
  export/timed_reference.py implements it), so this package never imports `export`.
- table.py: the console table drawn from what `run_bench` returns.
- flops.py: the work per frame counted from the ONNX graphs and the machine's matmul peak.
- worker.py: the runtime-only subprocess (peak memory, start-up time).

The command itself is proxytta/cmd_bench.py (it only parses). Nothing is imported here, so that the worker's
import time is the device side's own.
"""
