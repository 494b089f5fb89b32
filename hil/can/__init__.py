"""CAN side of the rig: the MIT-mode motor protocol, bus specs, and the node-side motor client.

* :mod:`hil.can.mit` -- pure, fast frame packing (no python-can import): MIT "mini cheetah"
  command/reply frames as CubeMars AK-series drivers speak them, the special frames, the force
  sensor frame.
* :mod:`hil.can.dbc` -- the rig's DBC, generated from device files (``python -m hil.can.dbc``).
* :mod:`hil.can.bus` -- ``INTERFACE:CHANNEL`` specs, opening a python-can bus, per-site defaults.
* :mod:`hil.can.client` -- :class:`~hil.can.client.MotorClient`, used by the master/slave nodes.

The frame formats are documented in docs/devices.md and described in devices/paper_rig.dbc.
"""
