"""karnet_models: the KARNet world model, the heads trained on it, and their training.

The flow: `windows` reads T consecutive frames of one episode from a dataset's shards (with their
driving targets, `frame_targets`); `autoencoder` compresses a frame to a latent; `karnet` predicts the
next latent with a GRU, fused with the EKF state (none | early | late, paper or ego form); `features`
computes a head's frozen features once per split (`[l̂_{t+1}, l_t]`, the latent alone, or the states);
the heads are `classifier` (the driver's action) and `driving.waypoints` (waypoints and speed, driven by
`driving.policy` through a PID). `losses` holds the reconstruction losses, `metrics` and `quality`
the scores, `plots` the pictures, `errors` the package's errors.

`training` holds the stage registry (ae, karnet, classifier, waypoints) and the one loop every stage
shares; `evaluate` scores a classifier; `experiment` runs the paper's comparison and the closed-loop
tables above both libraries.
"""
