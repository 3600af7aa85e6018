"""What every benchmark does at its end: write its JSON next to the printed table."""
import json
import os
import platform
import time


def machine() -> dict:
    """Where a benchmark ran: Python and numpy versions, cores, load at the end."""
    import numpy as np
    return {"python": platform.python_version(), "numpy": np.__version__,
            "cpu_count": os.cpu_count(),
            "load_average_at_end": os.getloadavg() if hasattr(os, "getloadavg") else None}


def write_json(path: str, data) -> None:
    """Write ``data`` to ``path`` (folders made as needed) and say where."""
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path, "w") as f:
        json.dump(data, f, indent=2)
    print(f"wrote {path}")


def best_of(fn, repeats: int):
    """``(fn()'s last result, the best wall time of repeats calls)``: the best is the one
    least disturbed by the shared machine."""
    best, result = float("inf"), None
    for _ in range(repeats):
        t = time.perf_counter()
        result = fn()
        best = min(best, time.perf_counter() - t)
    return result, best


def best_time(fn, repeats: int) -> float:
    """Best wall time of ``repeats`` calls of ``fn()``."""
    return best_of(fn, repeats)[1]
