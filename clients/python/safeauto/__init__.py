"""Python client for safeauto-db, the multimodal retrieval database for driving experiences.

>>> from safeauto import Client
>>> c = Client("http://127.0.0.1:7878")
>>> c.create_collection("bx", schema="bddx")
"""

from .client import Client, SafeAutoError

__all__ = ["Client", "SafeAutoError"]
