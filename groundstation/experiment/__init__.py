"""Headless experiments driven by the ground station (no TUI).

``yaw``: the paper's Section 4.2 heading-coordination experiment (Fig. 13), see
:mod:`groundstation.experiment.yaw`.
"""
