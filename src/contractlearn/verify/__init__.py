"""Verified contraction: a sound upper bound on rho over regions of the state space (``contractlearn verify``).

* :mod:`.taylor_model`: second-order Taylor models of a JAX function over a box (the default bound);
* :mod:`.enclosure`: enclosures of a JAX function and its Jacobian over a box (the mean-value form);
* :mod:`.rate`: the bound on rho over one box;
* :mod:`.branch`: branch and bound over a region;
* :mod:`.basin`: the ball of starts a verified box guarantees to converge;
* :mod:`.invariance`: the forward-invariant union of verified boxes, and the starts it guarantees;
* :mod:`.reach`: tubes of Taylor models over many steps that carry X0 into the guaranteed ball;
* :mod:`.lyapunov`: a quadratic Lyapunov function, fitted on samples and proven to fall on a set holding X0;
* :mod:`.attraction`: the cells of a partition proven, by short orbit bounds, to reach the guaranteed ball;
* :mod:`.transfer`: what carries a learned-loop guarantee to the true system, from the model's error on data;
* :mod:`.verify`: the command's driver and its typed result;
* :mod:`.feedback`: the verifier's unverified boxes as a focus set for training.
"""

from .attraction import AttractionSet, attraction_set
from .basin import Basin, guaranteed_starts
from .branch import Partition, SearchSettings, bounder, search
from .enclosure import Enclosure, UnsupportedOperation, enclose
from .feedback import FocusReport, verifier_focus
from .invariance import InvariantSet, invariant_component
from .lyapunov import LyapunovCertificate, lyapunov_certificate
from .reach import ReachTubes, close_tubes
from .rate import BoxBound, ClosedLoop, mean_value_rate_bound, rate_bound, taylor_rate_bound
from .transfer import ModelErrorData, Transfer, transfer_terms
from .verify import Verification, VerifyConfig, verify_policy

__all__ = ["AttractionSet", "Basin", "BoxBound", "ClosedLoop", "Enclosure", "FocusReport", "InvariantSet",
           "LyapunovCertificate", "ModelErrorData", "Partition", "ReachTubes", "SearchSettings", "UnsupportedOperation", "Verification",
           "VerifyConfig", "attraction_set", "bounder", "close_tubes", "enclose", "guaranteed_starts",
           "invariant_component", "lyapunov_certificate", "mean_value_rate_bound", "rate_bound", "search",
           "taylor_rate_bound", "Transfer", "transfer_terms", "verifier_focus", "verify_policy"]
