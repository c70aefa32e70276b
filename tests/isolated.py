"""Run a test scenario function in a fresh interpreter, so an importer crash cannot take pytest down."""
import json
import os
import subprocess
import sys

TESTS = os.path.dirname(os.path.abspath(__file__))


def run_isolated(module: str, name: str, *args, timeout: float = 60):
    """Call `module.name(*args)` in a subprocess; return its JSON result, fail with its output."""
    code = (f"import sys, json; sys.path.insert(0, {TESTS!r}); import {module} as m; "
            f"r = m.{name}(*json.loads(sys.argv[1])); print('@@RESULT@@' + json.dumps(r))")
    p = subprocess.run([sys.executable, "-c", code, json.dumps(args)], capture_output=True, text=True,
                       timeout=timeout, cwd=TESTS)
    assert p.returncode == 0, f"scenario {name} failed (exit {p.returncode}):\n{p.stdout[-2000:]}\n{p.stderr[-4000:]}"
    lines = [ln for ln in p.stdout.splitlines() if ln.startswith("@@RESULT@@")]
    assert lines, p.stdout
    return json.loads(lines[-1][len("@@RESULT@@"):])
