"""Verified contraction: a sound upper bound on rho over regions of the state space (``contractlearn verify``).

* :mod:`.taylor_model`: second-order Taylor models of a JAX function over a box (the default bound);
* :mod:`.enclosure`: enclosures of a JAX function and its Jacobian over a box (the mean-value form);
* :mod:`.rate`: the bound on rho over one box;
* :mod:`.branch`: branch and bound over a region;
* :mod:`.basin`: the ball of starts a verified box guarantees to converge;
* :mod:`.invariance`: the forward-invariant union of verified boxes, and the starts it guarantees;
* :mod:`.lyapunov`: a quadratic Lyapunov function, fitted on samples and proven to fall on a set holding X0;
* :mod:`.transfer`: what carries a learned-loop guarantee to the true system, from the model's error on data;
* :mod:`.verify`: the command's driver and its typed result;
* :mod:`.feedback`: the verifier's unverified boxes as a focus set for training.
"""

#: Each public name and its module; a name loads its module on first use, so that the command's options
#: (:mod:`.command`) load without JAX.
_API = {
    "Basin": "basin", "guaranteed_starts": "basin",
    "Partition": "branch", "SearchSettings": "branch", "bounder": "branch", "search": "branch",
    "Enclosure": "enclosure", "UnsupportedOperation": "enclosure", "enclose": "enclosure",
    "FocusReport": "feedback", "verifier_focus": "feedback",
    "InvariantSet": "invariance", "invariant_component": "invariance",
    "LyapunovCertificate": "lyapunov", "lyapunov_certificate": "lyapunov",
    "BoxBound": "rate", "ClosedLoop": "rate", "mean_value_rate_bound": "rate", "rate_bound": "rate",
    "taylor_rate_bound": "rate",
    "ModelErrorData": "transfer", "Transfer": "transfer", "transfer_terms": "transfer",
    "Verification": "verify", "VerifyConfig": "verify", "verify_policy": "verify",
}


from .._lazy import lazy_getattr as _lazy_getattr  # noqa: E402

__getattr__ = _lazy_getattr(__name__, _API, globals())


__all__ = sorted(_API)
