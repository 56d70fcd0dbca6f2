//! The asset library: collections of furniture models, textures and photographs, each file with
//! the package it came from and its licence.
//!
//! A collection is a folder `collections/NAME/` with a `collection.json` (`package`, `version`,
//! `kind`: furniture | texture | photo, `licence_prefix`), the package's Debian `copyright` file,
//! and its files under `files/`. `tools/assets/install.sh` makes them from Debian packages; any
//! folder of the same shape works. [`Library::index`] scans them once into `library.json`:
//! furniture from Sweet Home 3D catalogues (`PluginFurnitureCatalog.properties`: model, size in
//! cm, category), textures by a category read from the file name, photographs as they are. Each
//! file's licence is the `License:` of the last stanza of the machine-readable copyright file
//! whose `Files:` patterns match `licence_prefix` + its path (Debian's rule).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::{serr, Result};

/// What a library entry is.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum AssetKind {
    Furniture,
    Texture,
    Photo,
}

/// One file of the library.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Asset {
    /// Path relative to the library root (`collections/NAME/files/...`).
    pub file: String,
    pub kind: AssetKind,
    /// Furniture: the catalogue's category in lower case ("living room", "exterior", ...);
    /// textures: a surface class from the name (see [`texture_category`]); photos: "photo".
    pub category: String,
    /// Furniture: the catalogue name; otherwise the file stem.
    pub name: String,
    /// Furniture: width (x), height (y, up), depth (z) in metres.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub size: Option<[f64; 3]>,
    /// Furniture: the catalogue's 3x3 model rotation (rows), when it has one.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rotation: Option<[[f64; 3]; 3]>,
    /// Furniture: the height (m) at which things can stand on it (`dropOnTopElevation`, cm).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub top: Option<f64>,
    /// Furniture: a door or a window (placed in walls).
    #[serde(default)]
    pub door_or_window: bool,
    pub collection: String,
    pub package: String,
    pub version: String,
    pub licence: String,
    /// Furniture: the model's author, as the catalogue gives it.
    #[serde(default, skip_serializing_if = "String::is_empty")]
    pub creator: String,
}

/// Every asset of a library root.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct Library {
    #[serde(skip)]
    pub root: PathBuf,
    pub assets: Vec<Asset>,
}

#[derive(Deserialize)]
struct CollectionInfo {
    package: String,
    version: String,
    kind: AssetKind,
    #[serde(default)]
    licence_prefix: String,
}

pub const LIBRARY_FILE: &str = "library.json";

impl Library {
    /// Scans `root/collections/*` and writes `root/library.json`.
    pub fn index(root: &Path) -> Result<Library> {
        let dir = root.join("collections");
        let mut names: Vec<PathBuf> = std::fs::read_dir(&dir)
            .map_err(|e| serr!("{}: cannot list the collections: {e}", dir.display()))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.join("collection.json").is_file())
            .collect();
        names.sort();
        if names.is_empty() {
            return Err(serr!(
                "{}: no collection (a folder with a collection.json); run tools/assets/install.sh",
                dir.display()
            ));
        }
        let mut assets = Vec::new();
        for c in &names {
            assets.extend(index_collection(root, c)?);
        }
        let lib = Library { root: root.to_path_buf(), assets };
        let json = serde_json::to_vec_pretty(&lib).map_err(|e| serr!("library.json: {e}"))?;
        crate::image_io::write_atomic(&root.join(LIBRARY_FILE), &json)?;
        Ok(lib)
    }

    /// Reads `root/library.json`.
    pub fn open(root: &Path) -> Result<Library> {
        let path = root.join(LIBRARY_FILE);
        let bytes = std::fs::read(&path).map_err(|e| {
            serr!(
                "{}: {e}; index the assets first (`matchgs datagen library --assets {}`)",
                path.display(),
                root.display()
            )
        })?;
        let mut lib: Library = serde_json::from_slice(&bytes).map_err(|e| serr!("{}: {e}", path.display()))?;
        lib.root = root.to_path_buf();
        Ok(lib)
    }

    pub fn path(&self, a: &Asset) -> PathBuf {
        self.root.join(&a.file)
    }

    /// The assets of `kind` whose category is one of `categories` (all of the kind when empty).
    pub fn select(&self, kind: AssetKind, categories: &[&str]) -> Vec<&Asset> {
        self.assets
            .iter()
            .filter(|a| a.kind == kind && (categories.is_empty() || categories.contains(&a.category.as_str())))
            .collect()
    }

    /// Counts by kind and category, for the `library` command's summary.
    pub fn summary(&self) -> BTreeMap<(AssetKind, String), usize> {
        let mut m = BTreeMap::new();
        for a in &self.assets {
            *m.entry((a.kind, a.category.clone())).or_insert(0) += 1;
        }
        m
    }
}

/// Writes a tiny example library under `root` (one textured cube model catalogued as a cabinet,
/// an exterior object and an ornament; procedural textures of six classes plus a normal map,
/// which the index must skip; one photograph), with licences, for tests and for trying
/// `compose` without installing the Debian assets. Index it with [`Library::index`].
pub fn write_example(root: &Path) -> Result<()> {
    let io = |e: std::io::Error| serr!("{}: {e}", root.display());
    let collection = |name: &str, kind: &str, prefix: &str, copyright: &str| -> Result<PathBuf> {
        let dir = root.join("collections").join(name);
        std::fs::create_dir_all(dir.join("files")).map_err(io)?;
        let info = format!(
            r#"{{"package": "example-{name}", "version": "1.0", "kind": "{kind}", "licence_prefix": "{prefix}"}}"#
        );
        std::fs::write(dir.join("collection.json"), info).map_err(io)?;
        std::fs::write(dir.join("copyright"), copyright).map_err(io)?;
        Ok(dir.join("files"))
    };
    let png = |path: &Path, seed: u32| -> Result<()> {
        let img = image::RgbImage::from_fn(32, 32, |x, y| {
            let v = (x * 7 + y * 13 + seed * 31) % 256;
            image::Rgb([v as u8, (255 - v) as u8, ((x * y + seed) % 256) as u8])
        });
        img.save(path).map_err(|e| serr!("{}: {e}", path.display()))
    };
    let files = collection(
        "furn",
        "furniture",
        "lib/",
        "Format: x\n\nFiles: *\nLicense: CC0\n\nFiles: lib/m/*\nCopyright: someone\nLicense: CC-BY-3.0\n",
    )?;
    std::fs::create_dir_all(files.join("m")).map_err(io)?;
    png(&files.join("m/cube.png"), 1)?;
    std::fs::write(files.join("m/cube.mtl"), "newmtl c\nKd 1 1 1\nmap_Kd cube.png\n").map_err(io)?;
    let mut obj = String::from("mtllib cube.mtl\nusemtl c\n");
    for x in [-1, 1] {
        for y in [-1, 1] {
            for z in [-1, 1] {
                obj += &format!("v {x} {y} {z}\n");
            }
        }
    }
    obj += "vt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\n";
    for f in [[1, 3, 4, 2], [5, 6, 8, 7], [1, 2, 6, 5], [3, 7, 8, 4], [1, 5, 7, 3], [2, 4, 8, 6]] {
        obj += &format!("f {}/1 {}/2 {}/3\nf {}/1 {}/3 {}/4\n", f[0], f[1], f[2], f[0], f[2], f[3]);
    }
    std::fs::write(files.join("m/cube.obj"), obj).map_err(io)?;
    std::fs::write(
        files.join("PluginFurnitureCatalog.properties"),
        "id=example\nlicense=CC-BY\n\
         name#1=Cabinet\ncategory#1=Living room\nmodel#1=/m/cube.obj\nwidth#1=80\nheight#1=90\ndepth#1=40\ndropOnTopElevation#1=85\ncreator#1=A\n\
         name#2=Bollard\ncategory#2=Exterior\nmodel#2=/m/cube.obj\nwidth#2=40\nheight#2=100\ndepth#2=40\n\
         name#3=Vase\ncategory#3=Miscellaneous\nmodel#3=/m/cube.obj\nwidth#3=15\nheight#3=25\ndepth#3=15\n\
         name#4=Missing\ncategory#4=Office\nmodel#4=/m/none.obj\nwidth#4=50\nheight#4=50\ndepth#4=50\n",
    )
    .map_err(io)?;
    let tex =
        collection("tex", "texture", "", "Files: *\nLicense: GPL-2+\n\nFiles: grass01.png\nLicense: public-domain\n")?;
    for (i, n) in ["wall01", "floor01", "grass01", "street01", "wood01", "wall01_nm"].iter().enumerate() {
        png(&tex.join(format!("{n}.png")), 10 + i as u32)?;
    }
    let photos = collection("photo", "photo", "", "Files: *\nLicense: CC-BY-SA-4.0\n")?;
    png(&photos.join("view.png"), 99)
}

fn index_collection(root: &Path, dir: &Path) -> Result<Vec<Asset>> {
    let collection = dir.file_name().and_then(|n| n.to_str()).unwrap_or("?").to_string();
    let info_path = dir.join("collection.json");
    let info: CollectionInfo =
        serde_json::from_slice(&std::fs::read(&info_path).map_err(|e| serr!("{}: {e}", info_path.display()))?)
            .map_err(|e| serr!("{}: {e}", info_path.display()))?;
    let copyright =
        std::fs::read(dir.join("copyright")).map(|b| String::from_utf8_lossy(&b).into_owned()).unwrap_or_default();
    let stanzas = parse_copyright(&copyright);
    let files = dir.join("files");
    let rel_root = |p: &Path| p.strip_prefix(root).unwrap_or(p).to_string_lossy().replace('\\', "/");
    let licence_of = |p: &Path| {
        let inner = p.strip_prefix(&files).unwrap_or(p).to_string_lossy().replace('\\', "/");
        licence_for(&stanzas, &format!("{}{inner}", info.licence_prefix))
    };
    let mut out = Vec::new();
    let base = |file: &Path, kind, category: String, name: String| Asset {
        file: rel_root(file),
        kind,
        category,
        name,
        size: None,
        rotation: None,
        top: None,
        door_or_window: false,
        collection: collection.clone(),
        package: info.package.clone(),
        version: info.version.clone(),
        licence: licence_of(file),
        creator: String::new(),
    };
    match info.kind {
        AssetKind::Furniture => {
            let cat = files.join("PluginFurnitureCatalog.properties");
            let text = std::fs::read(&cat).map_err(|e| serr!("collection {collection}: {}: {e}", cat.display()))?;
            for item in parse_catalog(&String::from_utf8_lossy(&text)) {
                let Some(model) = item.get("model") else { continue };
                let path = files.join(model.trim_start_matches('/'));
                let dims = ["width", "height", "depth"].map(|k| item.get(k).and_then(|v| v.trim().parse::<f64>().ok()));
                let (Some(w), Some(h), Some(d)) = (dims[0], dims[1], dims[2]) else { continue };
                if !(path.is_file() && w > 0.0 && h > 0.0 && d > 0.0) {
                    continue; // a catalogue entry without its model or size cannot be placed
                }
                let mut a = base(
                    &path,
                    AssetKind::Furniture,
                    item.get("category").map_or("misc".into(), |c| c.trim().to_lowercase()),
                    item.get("name").cloned().unwrap_or_default(),
                );
                a.size = Some([w / 100.0, h / 100.0, d / 100.0]);
                a.rotation = item.get("modelRotation").and_then(|r| parse_rotation(r));
                a.top = item
                    .get("dropOnTopElevation")
                    .and_then(|v| v.trim().parse::<f64>().ok())
                    .map(|t| t / 100.0)
                    .filter(|&t| t > 0.0 && t <= h / 100.0);
                a.door_or_window = item.get("doorOrWindow").is_some_and(|v| v.trim() == "true");
                a.creator = item.get("creator").cloned().unwrap_or_default();
                out.push(a);
            }
        }
        kind @ (AssetKind::Texture | AssetKind::Photo) => {
            let mut images = Vec::new();
            walk_images(&files, &mut images);
            images.sort();
            for p in images {
                let stem = p.file_stem().and_then(|s| s.to_str()).unwrap_or("").to_string();
                let category = match kind {
                    AssetKind::Photo => Some("photo".to_string()),
                    _ => texture_category(&p.to_string_lossy()),
                };
                if let Some(category) = category {
                    out.push(base(&p, kind, category, stem));
                }
            }
        }
    }
    Ok(out)
}

fn walk_images(dir: &Path, out: &mut Vec<PathBuf>) {
    let Ok(rd) = std::fs::read_dir(dir) else { return };
    for e in rd.flatten() {
        let p = e.path();
        if p.is_dir() {
            walk_images(&p, out);
        } else if p
            .extension()
            .and_then(|e| e.to_str())
            .is_some_and(|e| matches!(e.to_ascii_lowercase().as_str(), "jpg" | "jpeg" | "png"))
        {
            out.push(p);
        }
    }
}

/// The surface class of a texture from its path, or `None` for files that are not a surface's
/// colour (normal, specular and gloss maps; decals and transitions).
pub fn texture_category(path: &str) -> Option<String> {
    let lower = path.to_ascii_lowercase();
    let stem = lower.rsplit('/').next()?.rsplit_once('.').map_or(lower.as_str(), |(s, _)| s);
    if ["_nm", "_sm", "_gm", "_hm", "_h", "_n", "_s", "_glow", "_spec", "_bump"].iter().any(|s| stem.ends_with(s))
        || stem.contains("_way")
    {
        return None;
    }
    // First match wins: the more specific words first.
    const CLASSES: [(&str, &[&str]); 12] = [
        ("carpet", &["carpet", "rug"]),
        ("tile", &["tile", "blackandwhite"]),
        ("wallpaper", &["wallpaper"]),
        ("roof", &["roof"]),
        ("window", &["window"]),
        ("wood", &["wood", "parquet", "plank", "bark"]),
        ("floor", &["floor", "sidewalk", "pavement", "platstep"]),
        ("street", &["street", "road", "asphalt", "tex_streets"]),
        ("wall", &["wall", "concrete", "brick", "stone", "plaster", "facade"]),
        ("grass", &["grass", "hedge", "leaves", "jungle", "boxtree"]),
        ("ground", &["dirt", "desert", "soil", "rock", "snow", "sand", "terrain", "ground"]),
        ("material", &["metal", "mtl", "met", "tex_material", "fabric", "marble"]),
    ];
    CLASSES.iter().find(|(_, words)| words.iter().any(|w| lower.contains(w))).map(|(c, _)| c.to_string())
}

/// The `key#N=value` entries of a Sweet Home 3D catalogue, one map per N (keys without `#N`, the
/// catalogue header, are left out). Java properties escapes `\uXXXX`, `\:` and `\=` are decoded.
fn parse_catalog(text: &str) -> Vec<BTreeMap<String, String>> {
    let mut items: BTreeMap<u64, BTreeMap<String, String>> = BTreeMap::new();
    for line in text.lines() {
        let line = line.trim_start();
        if line.starts_with('#') || line.starts_with('!') {
            continue;
        }
        let Some((key, value)) = line.split_once('=') else { continue };
        let Some((k, n)) = key.trim().split_once('#') else { continue };
        let Ok(n) = n.parse::<u64>() else { continue };
        items.entry(n).or_default().insert(k.to_string(), unescape(value));
    }
    items.into_values().collect()
}

fn unescape(s: &str) -> String {
    let mut out = String::new();
    let mut it = s.chars().peekable();
    while let Some(c) = it.next() {
        if c != '\\' {
            out.push(c);
            continue;
        }
        match it.next() {
            Some('u') => {
                let hex: String = it.by_ref().take(4).collect();
                out.extend(u32::from_str_radix(&hex, 16).ok().and_then(char::from_u32));
            }
            Some('n') => out.push('\n'),
            Some('t') => out.push('\t'),
            Some(o) => out.push(o),
            None => {}
        }
    }
    out
}

fn parse_rotation(s: &str) -> Option<[[f64; 3]; 3]> {
    let v: Vec<f64> = s.split_whitespace().map(|x| x.parse().ok()).collect::<Option<_>>()?;
    (v.len() == 9 && v.iter().all(|x| x.is_finite()))
        .then(|| [[v[0], v[1], v[2]], [v[3], v[4], v[5]], [v[6], v[7], v[8]]])
}

/// `(patterns, licence)` of each `Files:` stanza of a Debian machine-readable copyright file.
fn parse_copyright(text: &str) -> Vec<(Vec<String>, String)> {
    let mut out = Vec::new();
    for stanza in text.split("\n\n") {
        let mut fields: BTreeMap<String, String> = BTreeMap::new();
        let mut current: Option<String> = None;
        for line in stanza.lines() {
            if line.starts_with(' ') || line.starts_with('\t') {
                if let Some(k) = &current {
                    let v = fields.entry(k.clone()).or_default();
                    v.push('\n');
                    v.push_str(line.trim());
                }
            } else if let Some((k, v)) = line.split_once(':') {
                current = Some(k.trim().to_string());
                fields.insert(k.trim().to_string(), v.trim().to_string());
            }
        }
        if let (Some(files), Some(lic)) = (fields.get("Files"), fields.get("License")) {
            let first = lic.lines().next().unwrap_or("").trim().to_string();
            out.push((files.split_whitespace().map(str::to_string).collect(), first));
        }
    }
    out
}

/// The licence of `path` under `stanzas`: the last stanza with a matching pattern.
fn licence_for(stanzas: &[(Vec<String>, String)], path: &str) -> String {
    stanzas.iter().rev().find(|(pats, _)| pats.iter().any(|p| glob(p.as_bytes(), path.as_bytes()))).map_or_else(
        || "unknown (no Files: stanza matches; see the collection's copyright file)".into(),
        |(_, l)| l.clone(),
    )
}

/// Debian copyright globs: `*` matches any run (slashes included), `?` one character.
fn glob(p: &[u8], s: &[u8]) -> bool {
    let (mut pi, mut si, mut star, mut mark) = (0, 0, None, 0);
    while si < s.len() {
        if pi < p.len() && (p[pi] == b'?' || p[pi] == s[si]) {
            pi += 1;
            si += 1;
        } else if pi < p.len() && p[pi] == b'*' {
            star = Some(pi);
            mark = si;
            pi += 1;
        } else if let Some(st) = star {
            pi = st + 1;
            mark += 1;
            si = mark;
        } else {
            return false;
        }
    }
    p[pi..].iter().all(|&c| c == b'*')
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn globs_follow_debian() {
        assert!(glob(b"*", b"a/b/c.png"));
        assert!(glob(b"Scopia/*", b"Scopia/x/y.obj"));
        assert!(!glob(b"Scopia/*", b"KatorLegaz/x.obj"));
        assert!(glob(b"base/textures/tex_*/wall0?.png", b"base/textures/tex_buildings/wall01.png"));
        assert!(!glob(b"nature/Aqua.jpg", b"nature/Aqua.jpeg"));
    }

    #[test]
    fn the_last_matching_stanza_gives_the_licence() {
        let text = "Format: x\n\nFiles: *\nCopyright: a\nLicense: GPL-2+\n\nFiles:\n base/a.png\n base/b.png\nCopyright: b\nLicense: CC-BY-3.0\n text of it\n";
        let s = parse_copyright(text);
        assert_eq!(licence_for(&s, "base/b.png"), "CC-BY-3.0");
        assert_eq!(licence_for(&s, "base/c.png"), "GPL-2+");
        assert!(licence_for(&[], "x").starts_with("unknown"));
    }

    #[test]
    fn catalogue_entries_and_escapes() {
        let text =
            "id=lib\nlicense=CC0\nname#1=Caf\\u00e9 table\nmodel#1=/a/t.obj\nwidth#1=80\n# comment\nname#2=Chair\n";
        let items = parse_catalog(text);
        assert_eq!(items.len(), 2);
        assert_eq!(items[0]["name"], "Café table");
        assert_eq!(items[0]["model"], "/a/t.obj");
        assert_eq!(parse_rotation("1 0 0 0 0 1 0 -1 0"), Some([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]]));
        assert_eq!(parse_rotation("1 0 0"), None);
    }

    #[test]
    fn texture_classes_from_names() {
        assert_eq!(texture_category("textures/tex_buildings/wall011.png").as_deref(), Some("wall"));
        assert_eq!(texture_category("textures/tex_buildings/wall011_nm.png"), None);
        assert_eq!(texture_category("textures/tex_nature/grass003_way_hor.jpg"), None);
        assert_eq!(texture_category("textures/tex_buildings/carpet001.png").as_deref(), Some("carpet"));
        assert_eq!(texture_category("x/beigeTile.jpg").as_deref(), Some("tile"));
        assert_eq!(texture_category("tex_nature/rock04.jpg").as_deref(), Some("ground"));
    }
}
