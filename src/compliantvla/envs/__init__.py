"""Environments: the Env protocol and backends (own MuJoCo scenes; LIBERO and ManiSkill later)."""
