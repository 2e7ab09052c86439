"""The estimator node: bus ``Sample`` → DualEstimator → bus ``Estimate``, one estimate per sample.

A thin shell (DESIGN §3.1): the conversions are nodes/estimator_messages.py; the filtering is
``magrehab.estimation.estimator.DualEstimator``, the same core the in-process evaluation and replay run, so the same
samples give the same estimates live and offline. Run: ``python -m magrehab.nodes.estimator --session S [--listen EP]
[--connect EP ...] [--platform FILE]``.
"""

from __future__ import annotations

from magrehab.contracts.config import PlatformParams
from magrehab.contracts.messages import Estimate, Sample
from magrehab.contracts.node_args import node_main
from magrehab.contracts.node_shape import Input, NodeShape, run_node
from magrehab.estimation.estimator import DualEstimator
from magrehab.nodes.estimator_messages import (  # noqa: F401  (re-exported: the node's conversions)
    MM_PER_M,
    estimate_message,
    estimator_input,
    filter_state,
    laser_position_m,
)

NODE_NAME = "estimator"


class EstimatorNode(NodeShape):
    """One ``Estimate`` per ``Sample`` (bundled samples in a replay answered with bundled estimates)."""

    name = NODE_NAME

    def __init__(self, params: PlatformParams) -> None:
        super().__init__()
        self.params, self.estimator = params, DualEstimator(params)
        self.inputs["sample"] = Input(Sample, self.on_sample, bundled=True)
        self.outputs["estimate"] = Estimate

    def on_sample(self, s: Sample) -> None:
        self.emit("estimate", estimate_message(self.estimator.step(estimator_input(self.params, s))))


def main(argv: list[str]) -> int:
    return run_node("magrehab.nodes.estimator", "The estimator node (EKFs) of a session.",
                    lambda args: EstimatorNode(args.params()), argv=argv)


if __name__ == "__main__":
    node_main(main, "magrehab.nodes.estimator")
