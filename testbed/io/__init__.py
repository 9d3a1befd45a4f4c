"""What a run leaves on disk and shows: run directories written atomically and read back
with bounds (:mod:`.rundir`), the Rerun recording (:mod:`.record`, the only rerun
importer), a summary as table rows (:mod:`.tables`), figures (:mod:`.plots`, the only
matplotlib importer), the files of a study directory (:mod:`.results`), the HTML report
(:mod:`.report`, the only plotly importer) and Rerun viewers (:mod:`.viewer`)."""
