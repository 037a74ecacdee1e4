"""The deployment: the manifest of what runs where (manifest.py), the router ACL built from it (topology.py), credentials, Dockerfile."""
