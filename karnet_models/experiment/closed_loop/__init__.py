"""highway-env in closed loop: the ingest camera, sensors and EKF, online, under a policy.

`policies` (what a policy sees and returns; the built-in expert and straight), `environment` (one
seeded episode and its result), `episodes` (the episodes of `karnet eval-drive` and of the drive table:
seeds, recording, summary), `episode_mcap` (an episode for Foxglove). The experiment layer holds it
because it needs karnet_data's highway source and karnet_models' policies both; DAgger's expert labels
and RL's environment over the same loop belong here too.
"""
