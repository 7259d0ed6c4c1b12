"""Python client and command line for the HTTP API (httpx + numpy only)."""
