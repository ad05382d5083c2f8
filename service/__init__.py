"""The zenoh detection worker: settings, codec, transport, batcher, predictor, worker, health, CLI."""
