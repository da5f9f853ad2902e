"""contractlearn: contraction policies, with honest certificates, from offline robot data.

Two process-wide settings come with the library, and nothing else changes on import:

* **JAX runs with float64 enabled.** The true dynamics, iLQR and the certificates run in float64, and
  diffilqrax (the iLQR solver) turns the same flag on when it is imported. Networks still train in
  float32 (``contractlearn.dynamics.DTYPE``), about twice as fast on a CPU; controllers run a trained
  policy in float64 (:class:`PolicyController`). Arrays you create with ``jnp.array(1.0)`` are then
  float64 by default.
* **OpenBLAS runs on one thread,** so that its thread pool does not compete with XLA's worker threads,
  which call LAPACK (the contraction rate) on a small CPU (docs/design.md).

Both take effect without importing JAX here: the import sets ``JAX_ENABLE_X64`` and
``OPENBLAS_NUM_THREADS``, which JAX and OpenBLAS read when they load. Where either was loaded before
contractlearn, the import sets the flag or the thread limit directly. Everything else loads on first use,
so that ``contractlearn --help`` does not wait for JAX.
"""

import os as _os
import sys as _sys

_os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
_os.environ["JAX_ENABLE_X64"] = "1"
if "jax" in _sys.modules:  # loaded before us: the variable came too late
    _sys.modules["jax"].config.update("jax_enable_x64", True)
if "numpy" in _sys.modules:  # its BLAS is loaded already and read the variable before it was set
    from threadpoolctl import threadpool_limits as _limits

    _limits(limits=1, user_api="blas")

__version__ = "0.1.0"

#: Each public name and the module that defines it; a name loads its module on first use.
_API = {
    "NoContraction": "contraction", "PaperLoss": "contraction", "PolicyConfig": "policy_training", "PolicyObjective": "contraction",
    "PolicyTrainingResult": "policy_training", "RateLoss": "contraction", "RatioLoss": "contraction",
    "TrackingOnly": "contraction", "contraction_rate": "contraction", "train_policy": "policy_training",
    "AbstractController": "controllers", "PolicyController": "controllers",
    "Dataset": "data",
    "DynamicsConfig": "dynamics", "DynamicsReport": "dynamics", "LearnedDynamics": "dynamics", "fit_dynamics": "dynamics",
    "CheckpointError": "errors", "ContractLearnError": "errors", "InputError": "errors", "TrainingDiverged": "errors",
    "Criterion": "evaluation", "Evaluation": "evaluation", "evaluate": "evaluation",
    "ContractionMetric": "policy", "Policy": "policy", "load_policy": "policy", "save_policy": "policy",
    "MethodResult": "results", "Skipped": "results", "StudyResult": "results", "SystemResult": "results",
    "AbstractSystem": "systems", "Box": "systems", "Car": "systems", "DataSystem": "systems",
    "DoublePendulum": "systems", "Drone": "systems", "define_system": "systems", "load_system": "systems",
    "ILQRDataConfig": "data.generate", "generate_dataset": "data.generate",
    "MPCConfig": "mpc", "MPCController": "mpc", "LQRTerminal": "mpc", "WeightTerminal": "mpc",
    "CertifyConfig": "certify", "Certificate": "certify", "certify_policy": "certify",
    "VerifyConfig": "verify", "Verification": "verify", "verify_policy": "verify",
    "StudyConfig": "study", "run_study": "study", "RunFolder": "study",
    "data_view": "equilibrium", "estimate_u_ref": "equilibrium", "EquilibriumEstimate": "equilibrium",
}


from ._lazy import lazy_getattr as _lazy_getattr  # noqa: E402

__getattr__ = _lazy_getattr(__name__, _API, globals())


def __dir__() -> list[str]:
    return sorted(__all__)


__all__ = sorted(_API) + ["__version__"]
