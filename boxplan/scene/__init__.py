"""The scene stage: readers -> Scenario -> ego-frame samples -> features, batches and the cache."""
