import os
import sys
import tempfile

sys.path.insert(0, os.path.dirname(__file__))  # test helpers (hf_tiny.py)
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
os.environ.setdefault("TOKENIZERS_PARALLELISM", "false")
# Tests build many small, identical programs (each train() call jits afresh): a persistent compilation cache
# shared by the session (and the subprocesses it starts) turns the repeats into cache hits.
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", os.path.join(tempfile.gettempdir(), "wh0_jax_test_xla_cache"))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")
# The tests compile many small programs on the CPU and run each a few times: LLVM's optimisation of the generated
# code costs more than it saves there (a third of a cold run's time). The HLO passes, and so the computation, are
# the same. Set for this process and the subprocesses it starts; a test that sets XLA_FLAGS itself keeps its own.
if "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_backend_optimization_level=0").strip()


# xdist hands whole files to its workers in this order (addopts: --no-loadscope-reorder), the other files after
# them in collection order: the files with the longest cold run times first, so that none of them is the run's
# tail with one core idle. (xdist's own order, by the number of tests in a file, put the files of a few long
# tests last.)
_LONGEST_FIRST = ("test_train.py", "test_infer.py", "test_retarget_solve.py", "test_policy.py",
                  "test_flash_attention.py", "test_preempt.py", "test_paligemma.py", "test_layer_scan.py",
                  "test_referring.py")


def pytest_collection_modifyitems(items):
    rank = {name: i for i, name in enumerate(_LONGEST_FIRST)}
    order = {id(item): i for i, item in enumerate(items)}
    items.sort(key=lambda item: (rank.get(os.path.basename(str(item.fspath)), len(rank)), order[id(item)]))
