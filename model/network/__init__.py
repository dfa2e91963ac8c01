"""The g3D-LF network and its losses: the typed config (`config`), the feature field over lifted CLIP patches
(`field`), volume rendering of novel-view rays and BEV cells (`render`), the transformer encoders (`encoders`),
the losses (`losses`) and the network that joins them (`g3dlf`)."""
