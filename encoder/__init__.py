"""The encoder: capture, tracking (LSM), skeleton fitting, and publication of BAP packets."""
