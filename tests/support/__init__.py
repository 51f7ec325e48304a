"""Helpers shared by the tests, imported as `from tests.support.<module> import ...`.

The one way tests share code: no test module imports another test module, nothing edits
sys.path (every folder under tests/ is a package, so pytest puts the repository root first).
"""
