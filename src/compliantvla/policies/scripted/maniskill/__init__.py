"""Stand-in policies for the ManiSkill3 tasks (T1 peg insertion, T2 charger plugging)."""
