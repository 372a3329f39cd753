"""The onboard node (``haptic vehicle``, SPEC §9): the guard on the vehicle's companion computer,
its zenoh side toward the master, and the adapters for the autopilot and the range sensor."""
