"""lapd interface contract: topic names, QoS profiles, units and message packing."""
