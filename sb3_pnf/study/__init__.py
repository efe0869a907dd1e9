"""The paper's experiments as one resumable command: study files, Ray execution, shared dynamics, reports."""
