"""The dashboard's parts: :mod:`.feed` (all Zenoh access) and :mod:`.view` (its model)."""
