"""The MuJoCo/MJX humanoid ratchet-screwing task: scene, functional env, renderer, demonstrator."""
