"""A hosted radio whose every node is serial and has no ground station (``sim-bridge up
--serial --gcs-url none``): its medium holds the serial nodes from the start (the bridge
died with a RadioError traceback, a medium of no nodes)."""

from __future__ import annotations

from sim_bridge import hil
from sim_bridge.radio import RadioConfig
from sim_bridge.serve import open_radio_hub
from sim_bridge.xbee import XBeeConfig


def test_a_radio_of_serial_nodes_only_opens():
    links = {1: "loop://", 2: "loop://"}
    hub = open_radio_hub([], "127.0.0.1", 0, None, RadioConfig.from_dict({}), 7, None, serial_nodes=links)
    hub = hil.open_serial_radio(hub, links, XBeeConfig.from_dict({"baud": 57600}), 7)
    try:
        assert sorted(hub.serial) == [1, 2] and hub.endpoints == {}
    finally:
        for ep in hub.serial.values():
            ep.close()
