"""Infrastructure under every layer: files written whole or not at all (:mod:`.io`), files read with checks
(:mod:`.filecheck`), thread counts (:mod:`.threads`) and devices (:mod:`.devices`)."""
