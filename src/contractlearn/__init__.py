"""contractlearn: contraction policies, with honest certificates, from offline robot data.

Importing contractlearn turns on JAX's float64 support, as diffilqrax (the iLQR solver) does on import
anyway: the true dynamics and iLQR run in float64, while every network trains in float32 (``DTYPE``),
about twice as fast on a CPU. Controllers run a trained policy in float64 (:class:`PolicyController`).

OpenBLAS runs single-threaded, so that its own thread pool does not compete with XLA's two worker
threads, which call LAPACK (the contraction rate) on this 2-core CPU. This was the first suspect of
a deadlock, which turned out to need its own fix (batched rates in chunks,
:data:`contractlearn.contraction.LAPACK_CHUNK`; see docs/design.md).
"""

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # takes effect if numpy/scipy are not loaded yet

import jax  # noqa: E402
import scipy.linalg  # noqa: E402,F401  (loads the LAPACK that jaxlib's kernels call, so that it is limited below)
from threadpoolctl import threadpool_limits  # noqa: E402

jax.config.update("jax_enable_x64", True)
threadpool_limits(limits=1, user_api="blas")  # for libraries already loaded before this import

from .contraction import (PaperLoss, PolicyConfig, PolicyObjective, PolicyTrainingResult, RateLoss, RatioLoss,  # noqa: E402
                          TrackingOnly, contraction_rate, sample_ball, train_policy)
from .controllers import AbstractController, PolicyController  # noqa: E402
from .data import Dataset  # noqa: E402
from .dynamics import DynamicsConfig, DynamicsReport, LearnedDynamics, fit_dynamics  # noqa: E402
from .errors import CheckpointError, ContractLearnError, InputError, TrainingDiverged  # noqa: E402
from .evaluation import Criterion, Evaluation, evaluate  # noqa: E402
from .policy import ContractionMetric, Policy, load_policy, save_policy  # noqa: E402
from .results import MethodResult, Skipped, StudyResult, SystemResult  # noqa: E402
from .systems import AbstractSystem, Box, Car, DataSystem, DoublePendulum, Drone, define_system, load_system, make_system  # noqa: E402

# heavier parts (the iLQR solver, the study, the certificate) load on first use
_LAZY = {
    "ILQRDataConfig": "data.generate", "generate_dataset": "data.generate",
    "MPCConfig": "mpc", "MPCController": "mpc", "LQRTerminal": "mpc", "WeightTerminal": "mpc",
    "CertifyConfig": "certify", "Certificate": "certify", "certify": "certify",
    "VerifyConfig": "verify", "Verification": "verify", "verify_policy": "verify",
    "StudyConfig": "study", "run_study": "study", "RunFolder": "study",
    "data_view": "equilibrium", "estimate_u_ref": "equilibrium", "EquilibriumEstimate": "equilibrium",
}


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [
    "AbstractController", "AbstractSystem", "Box", "Car", "CheckpointError", "ContractLearnError",
    "ContractionMetric", "Criterion", "DataSystem", "Dataset", "DoublePendulum", "Drone", "DynamicsConfig", "DynamicsReport",
    "Evaluation", "InputError", "LearnedDynamics", "MethodResult", "PaperLoss", "Policy", "PolicyConfig",
    "PolicyController", "PolicyObjective", "PolicyTrainingResult", "RateLoss", "RatioLoss", "Skipped", "StudyResult",
    "SystemResult", "TrackingOnly", "TrainingDiverged", "contraction_rate", "define_system", "evaluate",
    "fit_dynamics", "load_policy", "load_system", "make_system", "sample_ball", "save_policy", "train_policy",
    *_LAZY,
]
