"""The ``bench`` parent imports every benchmark module for its arguments: these load neither torch nor Ray."""

import subprocess
import sys

import pytest


@pytest.mark.parametrize("module", ["mavlink", "ray_rollout", "ddp", "ddp_sft", "gpu"])
def test_bench_module_imports_neither_torch_nor_ray(module):
    code = (f"import sys, sb3_worldvln.bench.{module}; "
            "sys.exit(','.join(m for m in ('torch', 'ray', 'stable_baselines3') if m in sys.modules) or None)")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
