"""The low-level CBF-QP (37): the safety filter, its compiled kernel, benchmark."""
