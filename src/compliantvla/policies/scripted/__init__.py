"""Stand-in policies: scripted from privileged sim state, emitting exactly what a VLA emits."""
