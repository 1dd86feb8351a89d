"""ManiSkill3 workers: scene extraction, motion-planned demos, SAC with remote rewards.

Needs the ManiSkill extra (``scripts/setup-maniskill.sh``): mani-skill 3.0.1, torch,
stable-baselines3, and a Vulkan driver (Mesa ≥ 24.3) for SAPIEN.
"""
