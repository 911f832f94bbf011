"""karnet_models: the KARNet world model and its training.

The flow: `windows` reads T consecutive frames of one episode from a dataset's shards; `autoencoder`
compresses a frame to a latent vector; `karnet` predicts the next latent with a GRU, fused with the EKF
state (none | early | late); `classifier` predicts the driver's action from `[l̂_{t+1}, l_t]`.
`train` holds the one training loop the three stages share, `evaluate` scores a classifier.
"""
