"""The control plane (docs/design.md, "The control seam"): who offloads (``x``) and where each frame is split
(``y``). ``Policy`` decides for the fleet on the edge from every vehicle's latest ``VehicleReport``; a vehicle's
``Chooser`` may decide for itself (D-HEAD) and falls back to the edge's answer."""

from livemap.control.baselines import EdgeOffloadingPolicy, LocalProcessingPolicy, RandomOffloadingPolicy
from livemap.control.dhead import DHeadChooser, DHeadPolicy
from livemap.control.head import HeadPolicy, LitePolicy
from livemap.control.policy import (CHOOSERS, POLICIES, ChannelQuality, Chooser, Decision, EdgeChooser, Hardware,
                                    Policy, StaticPolicy, VehicleReport, build_chooser, build_policy)

# The paper's baselines join the registry here: they import Decision from livemap.control.policy, which therefore
# cannot import them.
POLICIES.update(eo=EdgeOffloadingPolicy, lp=LocalProcessingPolicy, ro=RandomOffloadingPolicy, head=HeadPolicy,
                lite=LitePolicy, dhead=DHeadPolicy)
CHOOSERS.update(dhead=DHeadChooser)

__all__ = ["ChannelQuality", "Chooser", "Decision", "EdgeChooser", "Hardware", "Policy", "StaticPolicy",
           "VehicleReport", "build_chooser", "build_policy"]
