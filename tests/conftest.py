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

