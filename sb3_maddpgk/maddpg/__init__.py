from sb3_maddpgk.maddpg.maddpg import MADDPG

__all__ = ["MADDPG"]
