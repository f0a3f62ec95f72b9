"""Measurement campaigns in and out: the `Measurements` container, layouts, readers and writers, pre-fit checks, the model-directory store."""
