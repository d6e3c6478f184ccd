"""The secure profile: the PKI, session settings and access control derived from it, and the
router's log of refused messages."""
