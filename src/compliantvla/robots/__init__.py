"""Real robots: the Franka (Panda, FR3) through pylibfranka, and the protocol simulator
``compliantvla robot-sim`` that proves the same path in CI (``docs/franka.md``)."""
