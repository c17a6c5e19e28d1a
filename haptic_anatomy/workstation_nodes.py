"""The workstation's nodes, in start order: each node's name (also its console script in
``setup.py``), the module that runs it (``python -m``) and its parameter file in the package's
``config/``. The demo (:mod:`haptic_anatomy.demo.supervisor`) and
``launch/workstation.launch.py`` both start the nodes from this table.
"""

#: (node name = console script, module, parameter file in config/), in start order
NODES = (('session_recorder', 'haptic_anatomy.recorder_node', 'recorder.yaml'),
         ('simulator', 'haptic_anatomy.simulator_node', 'simulator.yaml'),
         ('haptic_bridge', 'haptic_bridge.bridge_node', 'bridge.yaml'),
         ('virtual_device', 'haptic_bridge.virtual_device', 'virtual_device.yaml'))
