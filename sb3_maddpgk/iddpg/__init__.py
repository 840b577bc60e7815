from sb3_maddpgk.iddpg.iddpg import IDDPG

__all__ = ["IDDPG"]
