"""From images to verified matches: features, pairing, matching, two-view geometry."""
