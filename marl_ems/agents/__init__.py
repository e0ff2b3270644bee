"""Agent kinds of ``ems_corridor_v0`` beyond the CAVs: the signal agents (``tls_*``)."""
