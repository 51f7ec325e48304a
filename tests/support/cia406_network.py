"""A Cia406Driver's receive callbacks on a canopen Network with no bus, fed by Network.notify.

The wiring is what the driver's _connect does after its SDO set-up (TPDO 1 with position and
status, the PDO and EMCY callbacks), so frames reach the driver through canopen's own dispatch.
"""

from __future__ import annotations

import canopen

from drivers import cia406_profile as profile
from drivers.cia406 import Cia406Driver


def on_a_network(driver: Cia406Driver) -> canopen.Network:
    """Wire `driver` (node driver.node_id) to a new bus-less Network and return the network."""
    network = canopen.Network()
    node = canopen.RemoteNode(driver.node_id, profile.build_object_dictionary(driver.node_id))
    network.add_node(node)
    pdo = node.tpdo[1]
    pdo.clear()
    for index, subindex, _bits in profile.POSITION_STATUS_MAPPING:
        pdo.add_variable(index, subindex)
    pdo.cob_id = profile.tpdo_cob_id(1, driver.node_id)
    pdo.enabled = True
    pdo.subscribe()
    pdo.add_callback(driver._on_pdo)
    node.emcy.add_callback(driver._on_emcy)
    return network
