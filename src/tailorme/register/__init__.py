"""Registration of a body scan of any topology, frame, units and standing pose to the template
(between :mod:`tailorme.population`, whose Anny correspondence it uses, and the model stages
that consume its template-topology skins)."""
