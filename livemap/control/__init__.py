"""The control plane (docs/design.md, "The control seam"): who offloads (``x``) and where each frame is split
(``y``). ``Policy`` decides for the fleet on the edge from every vehicle's latest ``VehicleReport``; a vehicle's
``Chooser`` may decide for itself (D-HEAD) and falls back to the edge's answer."""

from livemap.control.baselines import EdgeOffloadingPolicy, LocalProcessingPolicy, RandomOffloadingPolicy
from livemap.control.dhead import DHeadChooser, DHeadPolicy
from livemap.control.head import HeadPolicy, LitePolicy
from livemap.control.policy import (CHOOSERS, POLICIES, ChannelQuality, Chooser, Decision, EdgeChooser, Hardware,
                                    Policy, StaticPolicy, VehicleReport, build_chooser, build_policy)
from livemap.control.rm import RmPolicy
from livemap.control.strict import HeadStrictPolicy

# The algorithms join the registry here (they import Decision from livemap.control.policy, which therefore cannot
# import them). It is the one list of them: `livemap sim --algo`, `livemap sim evaluate`, the experiments.
POLICIES.update({"eo": EdgeOffloadingPolicy, "lp": LocalProcessingPolicy, "ro": RandomOffloadingPolicy,
                 "head": HeadPolicy, "head-strict": HeadStrictPolicy, "lite": LitePolicy, "dhead": DHeadPolicy,
                 "rm": RmPolicy})
CHOOSERS.update(dhead=DHeadChooser)

__all__ = ["ChannelQuality", "Chooser", "Decision", "EdgeChooser", "Hardware", "Policy", "StaticPolicy",
           "VehicleReport", "build_chooser", "build_policy"]
