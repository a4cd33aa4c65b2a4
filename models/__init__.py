"""The shipped model bundles (`amr.models`): package data of the wheel, so that a plain install
finds its default bundle, `indoor`. Each bundle is a folder; see its MODEL_CARD.md."""
