"""Suite-wide settings. Under pytest-xdist (``make test`` runs 2 workers on this project's 2-core machine) each
worker keeps torch to one intra-op thread, so two workers do not fight over the same cores; every result in the
project is the same with any number of threads (tests that need several threads set them themselves).

A shell without job control starts a background command (``make test &``) with SIGINT ignored, and Python then
leaves it ignored, in this process and in every one it starts. The tests that send a Ctrl-C need it handled, so the
suite puts Python's own handler back."""

import os
import signal

import torch

if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)

if os.environ.get("PYTEST_XDIST_WORKER"):
    torch.set_num_threads(1)


# Under `make test` the two workers take whole modules (--dist loadscope) in collection order; the modules that take
# longest (measured with --durations=0) go first, so the short ones fill in at the end and both workers finish
# close together. A module not named keeps its place after these; a stale list costs balance, never a test.
LONGEST_FIRST = ("test_sweep.py", "test_sgpo.py", "test_reliability.py", "test_train.py", "test_notebooks.py",
                 "test_oracle.py", "test_rrl.py", "test_docs.py", "test_report.py", "test_architecture.py",
                 "test_terminal_cost.py", "test_run_dir_is_data.py", "test_quickstart.py", "test_agent.py")


def pytest_collection_modifyitems(items):
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: a module's own order is kept
