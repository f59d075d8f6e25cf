"""What every part of the detector leans on: argument checks (:mod:`.validation`), poses and frame conversions
(:mod:`.geometry`), box geometry, IoU and NMS (:mod:`.boxes`) and atomic file writes (:mod:`.io`)."""
