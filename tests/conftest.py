import os
import warnings

os.environ.setdefault("LITELLM_LOCAL_MODEL_COST_MAP", "True")
os.environ.setdefault("OMP_NUM_THREADS", "1")
warnings.filterwarnings("ignore", category=DeprecationWarning)

import gapl.decision.config  # noqa: E402,F401  registers gapl_ppo_schema, which recipes/config/gapl_ppo.yaml composes


def pytest_sessionfinish(session, exitstatus):
    """Write the reliability tests' fault counts (``tests/fault_counts.py``) to ``GAPL_FAULT_REPORT``."""
    path = os.environ.get("GAPL_FAULT_REPORT")
    if path:
        from fault_counts import write_report

        write_report(path)
