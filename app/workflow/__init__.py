"""The commissioning steps as actions over link, store and core (no Qt).

Used by the headless ``uwbc commission`` and by the wizard's background workers alike; the
step order and the "can I go on?" rules are in ``app.core.site.flow``.
"""
