"""FIRE-VLA plugin: the paper's math and the hook protocols, with torch + numpy only.

Modules: trajectory (answer spans), reward (Eq. 1), groups (Eq. 2-3), router (Eq. 4 and the
frozen detector), privileged (Eq. 5 contexts), psd (Eq. 6-7), losses (GRPO, Eq. 8),
hooks (protocols + registry), metrics (evaluation statistics).
"""

__version__ = "0.1.0"
