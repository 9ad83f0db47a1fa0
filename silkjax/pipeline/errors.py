"""The pipeline's user-facing error."""

from __future__ import annotations


class PipelineError(Exception):
    """A user-facing error of the pipeline: one sentence naming the file, frame or folder and
    what to do; the command line prints it and exits with status 1."""
