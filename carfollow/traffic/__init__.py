"""The package's second job: learned drivers in traffic (closed-loop platoons, rings, a traffic mix).

``python -m carfollow.traffic`` (make traffic) runs :func:`carfollow.traffic.job.run`; the
measures live in :mod:`.stability` (string stability), :mod:`.ring` (stop-and-go waves),
:mod:`.mix` (driver archetypes, fundamental diagram) and :mod:`.replay` (platoons against
observation). docs/traffic.md documents every formula.
"""
