"""Coaches: the Coach protocol, the offline rule coach, the VLM coach and the async runner."""
