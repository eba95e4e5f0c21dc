"""Who may call the API, and how much: API keys, their scopes and limits, request rates.

- :mod:`.keys`: the key file (hashes, scopes, per-key limits) and key lookup.
- :mod:`.ratelimit`: token buckets per caller and endpoint group.
- :mod:`.exposure`: whether a listening address needs keys.

No HTTP here: :mod:`svdag_service.api.auth` turns these into 401/403/429 answers.

May import: :mod:`svdag_service.settings`, :mod:`svdag_service.fileio` and :mod:`svdag`.
"""
