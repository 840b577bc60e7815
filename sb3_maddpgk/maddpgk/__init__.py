from sb3_maddpgk.maddpgk.maddpgk import MADDPGK
from sb3_maddpgk.maddpgk.policies import MADDPGKPolicy, MlpPolicy

__all__ = ["MADDPGK", "MADDPGKPolicy", "MlpPolicy"]
