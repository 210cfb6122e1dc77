"""Deployment: zenoh nodes (policy, shaper, hardware-in-the-loop vehicle), wire format, depth adapter."""
