"""DDPG's parts (Algorithm 1): its config, the losses and update, the replay buffers, the
networks and the per-episode rows; `arbjax.ddpg` assembles them into the training loop."""
