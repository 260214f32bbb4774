"""compliantvla: make VLA robot policies safe in contact.

A VLA emits end-effector delta chunks; a coach (VLM or the embedded offline coach) names the contact
phase and picks an anisotropic Cartesian stiffness; a force-adaptive factor scales it down when
force rises; a 1 kHz variable impedance controller tracks the VLA's targets with that compliance.

The core (`formats`, `rotations`, `tasks`, `impedance`, `controller`, `safety`, `adaptor`,
`coach.base`, `policies.base`) imports only numpy. `formats` holds the data contracts every part
speaks (envs/ and policies/ import it, not each other). Simulators are imported inside the backends
that need them.
"""

__version__ = "0.1.0"


def make(task: str = "R2", stage: str = "adaptor", coach: str = "offline", **kwargs):
    """A gymnasium env for one task and stage (``compliantvla.gym_env.CompliantVLAEnv``): reset(seed),
    step(action_row); imports gymnasium and the task's simulator only when called."""
    from compliantvla.gym_env import make as _make

    return _make(task, stage, coach, **kwargs)
