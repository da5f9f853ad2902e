"""The study's verification job (``reproduce --verify``): the verifiable policy's closed loops verified
soundly (:mod:`contractlearn.verify`) within a work budget, into the run folder's ``verification.json``,
which the report's "Verified" section reads.

The learned closed loop is verified on every system, since it is the one a user with data has; the true
closed loop too where the system has true dynamics. Each is a cached stage keyed by the policy's own
stage key and the verification's settings, so a rerun with the same settings finds it done.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

from ..methods import CONTRACTION_VERIFIABLE
from .stages import Stage, key_of


def verify_config(boxes: int, beta: float = 0.999):
    """The settings of one study verification of ``boxes`` boxes: below
    :class:`~contractlearn.verify.VerifyConfig`'s boxes, the other searches' work in the proportion its
    defaults give them to its own boxes (each at least a small search's); from there on its defaults, as
    ``contractlearn verify --boxes N`` has them, so that the study's verdicts are that command's."""
    from ..verify import VerifyConfig

    d = VerifyConfig()

    def share(name: str, least: int) -> int:
        return max(least, round(getattr(d, name) * min(boxes, d.boxes) / d.boxes))

    return d.replace(beta=beta, boxes=boxes, centred_boxes=share("centred_boxes", 64),
                     x0_ball_boxes=share("x0_ball_boxes", 256), lyapunov_cells=share("lyapunov_cells", 1024))


def loop_boxes(boxes: int, dynamics: str) -> int:
    """The boxes of a study verification on the ``dynamics`` loop, ``boxes`` being the learned loop's: the
    true loop gets them in :data:`~contractlearn.verify.verify.DEFAULT_BOXES`' proportion (its boxes cost
    more), at least 64."""
    from ..verify.verify import DEFAULT_BOXES

    return max(64, boxes * DEFAULT_BOXES[dynamics] // DEFAULT_BOXES["learned"])


class VerificationStage(Stage):
    """``policy`` verified on the ``dynamics`` closed loop of the run folder, with ``config``."""

    def __init__(self, folder, policy: str, policy_key: str, dynamics: str, config):
        self.run_folder, self.policy, self.policy_key, self.dynamics, self.config = (folder, policy, policy_key,
                                                                                      dynamics, config)
        self.folder: Path = folder.policy(policy) / f"verification_{dynamics}"
        self.label = f"{folder.path.name}: verifying {policy} ({dynamics} closed loop, {config.boxes} boxes)"

    @property
    def key(self) -> str:
        return key_of(self.policy_key, self.dynamics, self.config.to_json())

    def run(self):
        from ..verify.run import verify_run

        self.folder.mkdir(parents=True, exist_ok=True)
        done = verify_run(self.run_folder, self.policy, self.dynamics, config=self.config)
        summary = done.result.to_json()
        return summary, {"summary": summary}

    def load(self, info: dict[str, Any]):
        from ..verify.run import entry_key, record

        # the folder's file may have lost the entry (a later `verify` of another setting replaces it)
        doc = self.run_folder.verification
        entries = json.loads(doc.read_text()) if doc.exists() else {}
        if entries.get(entry_key(self.policy, self.dynamics)) != info["summary"]:
            record(self.run_folder, self.policy, self.dynamics, info["summary"])
        return info["summary"]


def verification_job(ref, config_json, folder, force) -> dict[str, Any]:
    """Verify the study's verifiable policy on its learned closed loop, and on the true one where the
    system has it; returns the time each took (the summary's timings)."""
    from .inputs import policy_inputs
    from .jobs import _context

    system, config, ctx = _context(ref, config_json, folder, force)
    method = CONTRACTION_VERIFIABLE
    inputs = policy_inputs(system, config, ctx, [0], fitted=True)
    policy_key = inputs.stage(method, 0, config, ctx.folder).key
    timings = {}
    for dynamics in ("learned", "true") if system.has_true_dynamics else ("learned",):
        t = time.perf_counter()
        cfg = verify_config(loop_boxes(config.verify_boxes, dynamics))
        VerificationStage(ctx.folder, method.name, policy_key, dynamics, cfg).get(ctx)
        timings[f"verification_{dynamics}"] = time.perf_counter() - t
    return timings
