"""Loop closure: place recognition on keyframes (:mod:`.places`), the pose graph
(:mod:`.graph`), and the closer that joins them to a pose source (:mod:`.closer`)."""
