"""Packaged detector configs (YAML, OpenPCDet keys): released.yaml, paper.yaml, tiny.yaml.

Load them with `cmfiou_ref.models.load_config(name)`; each file's header says where its values come from.
"""
