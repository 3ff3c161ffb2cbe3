"""Virtual pyeloplasty: find the UPJ narrowing of a pre-operative lumen (`cfd.pyeloplasty.narrowing`)
and replace it by the funnel-shaped anastomosis of an Anderson-Hynes dismembered pyeloplasty
(`cfd.pyeloplasty.operation`); `cfd.pyeloplasty.arguments` checks the two options and is light
enough for the command line to import before it reads anything."""
