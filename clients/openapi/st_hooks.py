"""Schemathesis hooks for check.sh (loaded through SCHEMATHESIS_HOOKS).

A snapshot upload is a tar file: send the generated body as raw bytes, as schemathesis does for
application/octet-stream (it has no serializer of its own for application/x-tar), so the upload
route is exercised too (with bytes that are not a snapshot, it must answer 400 invalid_snapshot).
"""

import schemathesis

schemathesis.serializer.alias("application/x-tar", "application/octet-stream")
