"""Coaches: the Coach protocol, the offline coaches (rules v1, scenario library v2), the VLM coach,
the replay coach, the async runner and the factory that builds one from the ``--coach`` flags."""
