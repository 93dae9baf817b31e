//! The page's style sheet, inlined in a `<style>` element.

/// The page's style. Cells may break anywhere (`overflow-wrap: anywhere` lowers their
/// min-content width, so a table never widens the column), but headings keep whole words,
/// else the table layout shrinks every heading to one letter; under 760 px they may break
/// too, so narrow windows do not scroll sideways either.
pub(in crate::io) const CSS: &str = "\
*{box-sizing:border-box}
html{background:#ecebe7}
body{margin:0;font-family:system-ui,-apple-system,'Segoe UI',Roboto,'DejaVu Sans',Arial,sans-serif;color:#222;\
line-height:1.45;font-size:15px}
main{max-width:1000px;margin:0 auto;padding:12px 20px 40px;background:#fff;min-height:100vh}
h1{font-size:1.6em;margin:.3em 0 .2em}
h2{font-size:1.3em;border-bottom:2px solid #d8d6d0;padding-bottom:.15em;margin:1.6em 0 .6em}
h3{font-size:1.05em;margin:1.1em 0 .4em}
nav{font-size:.9em;color:#555}
nav a{color:#2a5db0;margin-right:.8em;text-decoration:none}
p{margin:.5em 0}
.intro{color:#444}
.missing{color:#888;font-style:italic}
.grid{display:flex;flex-wrap:wrap;gap:14px;align-items:flex-start}
figure{margin:0;flex:0 1 300px;max-width:100%;min-width:0}
figure.wide{flex:1 1 100%}
figure.lights{flex:0 1 460px}
figure.render{flex:0 1 300px}
figure img,figure svg{display:block;width:100%;height:auto;max-width:100%;background:#000}
figure.wide img{background:#fff;width:auto;max-width:100%;margin:0 auto}
figcaption{font-size:.82em;color:#555;margin-top:.25em;overflow-wrap:anywhere}
.side{flex:1 1 300px;min-width:0}
table{border-collapse:collapse;font-size:.86em;margin:.4em 0;max-width:100%}
th,td{border:1px solid #dedcd6;padding:2px 6px;text-align:left;vertical-align:top;overflow-wrap:anywhere}
th{background:#f4f3ef;font-weight:600;overflow-wrap:normal}
@media (max-width:760px){th{overflow-wrap:anywhere}main{padding:8px}}
td.n,table.numbers td{font-variant-numeric:tabular-nums}
.swatch{display:inline-block;width:.9em;height:.9em;border:1px solid #000;margin-right:.35em;vertical-align:-.1em}
.warnings{border:2px solid #c97a00;background:#fff5df;border-radius:4px;padding:4px 14px 6px;margin:.7em 0}
.warnings h2{border:none;margin:.3em 0;color:#7a4300}
.warnings ul{margin:.3em 0;padding-left:1.2em}
.warnings li{margin:.3em 0;overflow-wrap:anywhere}
.warnings .node{font-family:ui-monospace,'DejaVu Sans Mono',monospace;font-weight:600}
details{margin:.4em 0}
summary{cursor:pointer;color:#2a5db0}
pre{white-space:pre-wrap;overflow-wrap:anywhere;background:#f6f6f3;padding:8px;font-size:.8em;margin:.3em 0}
";
